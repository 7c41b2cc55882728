# Software in the loop: the firmware's law (../firmware/law.c) as a host shared library.
# Normally run by hardware/build.py (build_sil), which writes law_gen.h into GEN_DIR:
#   make -C hardware/sil GEN_DIR=... OUT=.../liblaw.so REAL=float|double
# No fused multiply-add and no fast-math: float arithmetic then rounds as IEEE single does,
# operation by operation, as avr-libc's does on the board (which also has no FMA).
GEN_DIR ?= $(abspath ../../build/hardware/gen)
OUT     ?= $(abspath ../../build/hardware/sil/liblaw.so)
REAL    ?= float
CC      ?= cc
CFLAGS  ?= -O2
CFLAGS  += -std=c11 -fPIC -Wall -Wextra -Wdouble-promotion -Werror -ffp-contract=off -fno-fast-math \
           -I$(GEN_DIR) -I../firmware
ifeq ($(REAL),double)
CFLAGS  += -DLAW_REAL=double -DLAW_DOUBLE
else
CFLAGS  += -DLAW_REAL=float
endif

$(OUT): law_sil.c ../firmware/law.c ../firmware/law.h $(GEN_DIR)/law_gen.h $(GEN_DIR)/protocol_gen.h
	mkdir -p $(dir $@)
	$(CC) $(CFLAGS) -shared -o $@ law_sil.c ../firmware/law.c -lm

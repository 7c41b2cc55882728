# Simulated board: C harness on libsimavr (Debian: libsimavr-dev, libelf-dev, pkg-config).
# Normally run by hardware/build.py, which first generates protocol_gen.h into GEN_DIR.
OUT     ?= $(abspath ../../build/hardware/harness)
GEN_DIR ?= $(abspath ../../build/hardware/gen)
CC      ?= cc
CFLAGS  ?= -O2 -g
CFLAGS  += -std=gnu11 -Wall -Wextra -Wno-unused-parameter -I$(GEN_DIR) $(shell pkg-config --cflags simavr simavrparts)
LDLIBS  += $(shell pkg-config --libs simavr simavrparts) -lelf

$(OUT)/simboard: simboard.c $(GEN_DIR)/protocol_gen.h | $(OUT)
	$(CC) $(CFLAGS) -o $@ $< $(LDLIBS)

$(OUT):
	mkdir -p $@

.PHONY: clean
clean:
	rm -f $(OUT)/simboard

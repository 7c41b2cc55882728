# Arduino build of the morphsurf firmware with Debian's arduino-mk (Uno by default; Mega 2560
# with BOARD_TAG=mega BOARD_SUB=atmega2560). Normally run by hardware/build.py, which first
# generates protocol_gen.h into GEN_DIR and the law layout's law_gen.h into LAW_GEN_DIR:
#   make -C hardware/firmware OBJDIR=... GEN_DIR=... LAW_GEN_DIR=...
# Flash a real board: add `upload MONITOR_PORT=/dev/ttyACM0` (your port).
ARDUINO_DIR   = /usr/share/arduino
ARDMK_DIR     = /usr/share/arduino
AVR_TOOLS_DIR = /usr
BOARD_TAG    ?= uno
BOARD_SUB    ?=
TARGET        = morphsurf_fw
ARDUINO_LIBS  =
# the control law (also built for the host: hardware/sil)
LOCAL_C_SRCS  = law.c
OBJDIR       ?= $(abspath ../../build/hardware/firmware)
GEN_DIR      ?= $(abspath ../../build/hardware/gen)
LAW_GEN_DIR  ?= $(GEN_DIR)
# the spare pin raised while the law evaluates (timed by the simulated board)
MARKER_PIN   ?= 12
CPPFLAGS     += -I$(GEN_DIR) -I$(LAW_GEN_DIR) -Wall -DMS_MARKER_PIN=$(MARKER_PIN)
# The core's serial ring-buffer sizes come from the law layout (hardware/lawspec.py); the core
# and the sketch must be built with the same sizes (hardware/build.py keeps one folder per set).
SERIAL_FLAGS ?= $(shell sed -n 's/^\#define MS_SERIAL_\([RT]X\)_BUFFER \([0-9]*\)$$/-DSERIAL_\1_BUFFER_SIZE=\2/p' $(GEN_DIR)/protocol_gen.h)
CPPFLAGS     += $(SERIAL_FLAGS)
# Debian's gcc-avr 5.4 defines DECIMAL_DIG only for C99; core 1.8.7 needs it in C++.
CXXFLAGS     += -DDECIMAL_DIG=__DECIMAL_DIG__
# make's built-in '%: %.cpp' rule would delete the packaged core header 'new'.
MAKEFLAGS    += --no-builtin-rules
include /usr/share/arduino/Arduino.mk

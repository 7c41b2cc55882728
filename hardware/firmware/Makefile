# Arduino Uno build of the morphsurf firmware with Debian's arduino-mk.
# Normally run by hardware/build.py, which first generates protocol_gen.h into GEN_DIR:
#   make -C hardware/firmware OBJDIR=$PWD/build/hardware/firmware GEN_DIR=$PWD/build/hardware/gen
# Flash a real board: add `upload MONITOR_PORT=/dev/ttyACM0` (your port).
ARDUINO_DIR   = /usr/share/arduino
ARDMK_DIR     = /usr/share/arduino
AVR_TOOLS_DIR = /usr
BOARD_TAG     = uno
TARGET        = morphsurf_fw
ARDUINO_LIBS  =
OBJDIR       ?= $(abspath ../../build/hardware/firmware)
GEN_DIR      ?= $(abspath ../../build/hardware/gen)
CPPFLAGS     += -I$(GEN_DIR) -Wall
# The core's serial ring-buffer sizes come from the spec (via the generated header); the core
# and the sketch must be built with the same sizes (hardware/build.py rebuilds both on a change).
SERIAL_FLAGS ?= $(shell sed -n 's/^\#define MS_SERIAL_\([RT]X\)_BUFFER \([0-9]*\)$$/-DSERIAL_\1_BUFFER_SIZE=\2/p' $(GEN_DIR)/protocol_gen.h)
CPPFLAGS     += $(SERIAL_FLAGS)
# Debian's gcc-avr 5.4 defines DECIMAL_DIG only for C99; core 1.8.7 needs it in C++.
CXXFLAGS     += -DDECIMAL_DIG=__DECIMAL_DIG__
# make's built-in '%: %.cpp' rule would delete the packaged core header 'new'.
MAKEFLAGS    += --no-builtin-rules
include /usr/share/arduino/Arduino.mk

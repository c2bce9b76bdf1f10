# The firmware-in-the-loop harness (s2r_hil.c) against Debian's libsimavr-dev and
# libsimavrparts (pkg-config simavr). Built from source into $(BUILD), never committed.
#
#   make -C firmware/hil               build/s2r_hil
#   make -C firmware/hil BUILD=/dir    into /dir (the tests build into their own tmp dirs)
BUILD   ?= build
CC      ?= cc
PKG     ?= pkg-config
SRC_DIR := $(patsubst %/,%,$(dir $(lastword $(MAKEFILE_LIST))))

SIMAVR_CFLAGS := $(shell $(PKG) --cflags simavr 2>/dev/null)
SIMAVR_LIBS   := $(shell $(PKG) --libs simavr 2>/dev/null || echo -lsimavr)

.PHONY: all clean
all: $(BUILD)/s2r_hil

$(BUILD)/s2r_hil: $(SRC_DIR)/s2r_hil.c | $(BUILD)
	$(CC) -std=gnu11 -O2 -Wall -Wextra -I/usr/include $(SIMAVR_CFLAGS) $< -o $@ $(SIMAVR_LIBS) -lm

$(BUILD):
	mkdir -p $@

clean:
	rm -rf $(BUILD)

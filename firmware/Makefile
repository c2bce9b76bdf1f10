# The s2r-uno firmware (ATmega328P at 16 MHz, plain avr-gcc/avr-libc, no Arduino core) and
# the host test of its protocol code. Everything is built in $(BUILD) (default firmware/build/).
#
#   make -C firmware          build/s2r_uno.elf and .hex, and their flash/RAM use
#   make -C firmware test     build the C++ vector test with g++ and run it on vectors.json
#   make -C firmware sim      the self-test build (streams SIM_FRAMES frames by itself, then
#                             stops the CPU), run under simavr; its UART output is on stderr
#                             (sim-elf: only build it, as build/s2r_uno_sim.elf)
#   make -C firmware sim-script   the same with a scripted host (s2r_uno/sim_script.h) that
#                             sends commands: ACK/ERR/EVENT replies, U, the watchdog, run mode
#   make -C firmware flash    avrdude to an Uno on $(PORT)
#
# BUILD=/some/dir puts every output there (the pytest tests build into their own tmp dirs).

MCU     ?= atmega328p
F_CPU   ?= 16000000UL
BUILD   ?= build
PORT    ?= /dev/ttyACM0
SIM_FRAMES    ?= 120
SIM_PERIOD_MS ?= 20
CFLAGS_EXTRA  ?=

AVR_CXX  ?= avr-g++
AVR_COPY ?= avr-objcopy
AVR_SIZE ?= avr-size
CXX      ?= g++
SIMAVR   ?= simavr
AVRDUDE  ?= avrdude
TIMEOUT  ?= timeout 60

SRC_DIR := $(patsubst %/,%,$(dir $(lastword $(MAKEFILE_LIST))))
PROTO   := $(SRC_DIR)/protocol
SKETCH  := $(SRC_DIR)/s2r_uno/s2r_uno.ino
HEADERS := $(PROTO)/s2r_protocol.h

AVR_FLAGS := -mmcu=$(MCU) -DF_CPU=$(F_CPU) -Os -std=gnu++11 -Wall -Wextra \
             -fno-exceptions -fno-threadsafe-statics -ffunction-sections -fdata-sections \
             -I$(PROTO) $(CFLAGS_EXTRA)
AVR_LDFLAGS := -mmcu=$(MCU) -Wl,--gc-sections -lm

.PHONY: all size test sim sim-elf sim-script sim-script-elf flash clean

all: $(BUILD)/s2r_uno.hex size

# --- the firmware -------------------------------------------------------------------------

$(BUILD)/run/s2r_uno.o: $(SKETCH) $(HEADERS) | $(BUILD)/run
	$(AVR_CXX) $(AVR_FLAGS) -x c++ -c $< -o $@
$(BUILD)/run/s2r_protocol.o: $(PROTO)/s2r_protocol.cpp $(HEADERS) | $(BUILD)/run
	$(AVR_CXX) $(AVR_FLAGS) -c $< -o $@
$(BUILD)/s2r_uno.elf: $(BUILD)/run/s2r_uno.o $(BUILD)/run/s2r_protocol.o
	$(AVR_CXX) $^ -o $@ $(AVR_LDFLAGS)
%.hex: %.elf
	$(AVR_COPY) -O ihex -R .eeprom $< $@

# flash = .text + .data (the initial values of .data are stored in flash); RAM = .data + .bss
# (the stack comes on top). The Uno has 32256 bytes of flash for a sketch (the bootloader
# takes 512 of the 32768) and 2048 bytes of RAM.
size: $(BUILD)/s2r_uno.elf
	$(AVR_SIZE) -B $<
	@$(AVR_SIZE) -B $< | awk 'NR==2 {printf "flash %d of 32256 bytes, RAM (data+bss) %d of 2048 bytes\n", $$1+$$2, $$2+$$3}'

# --- the self-test build for simavr ----------------------------------------------------------
SIM_FLAGS := -DS2R_SELFTEST_AT_BOOT=1 -DS2R_SIM_FRAMES=$(SIM_FRAMES) -DS2R_SIM_PERIOD_MS=$(SIM_PERIOD_MS)
$(BUILD)/sim/s2r_uno.o: $(SKETCH) $(HEADERS) | $(BUILD)/sim
	$(AVR_CXX) $(AVR_FLAGS) $(SIM_FLAGS) -x c++ -c $< -o $@
$(BUILD)/sim/s2r_protocol.o: $(PROTO)/s2r_protocol.cpp $(HEADERS) | $(BUILD)/sim
	$(AVR_CXX) $(AVR_FLAGS) -c $< -o $@
$(BUILD)/s2r_uno_sim.elf: $(BUILD)/sim/s2r_uno.o $(BUILD)/sim/s2r_protocol.o
	$(AVR_CXX) $^ -o $@ $(AVR_LDFLAGS)

# the same with a scripted host (s2r_uno/sim_script.h) instead of the auto start
$(BUILD)/script/s2r_uno.o: $(SKETCH) $(SRC_DIR)/s2r_uno/sim_script.h $(HEADERS) | $(BUILD)/script
	$(AVR_CXX) $(AVR_FLAGS) -DS2R_SELFTEST_AT_BOOT=1 -DS2R_SIM_SCRIPT=1 -x c++ -c $< -o $@
$(BUILD)/s2r_uno_script.elf: $(BUILD)/script/s2r_uno.o $(BUILD)/sim/s2r_protocol.o
	$(AVR_CXX) $^ -o $@ $(AVR_LDFLAGS)

sim-elf: $(BUILD)/s2r_uno_sim.elf
sim-script-elf: $(BUILD)/s2r_uno_script.elf
sim-script: $(BUILD)/s2r_uno_script.elf
	$(TIMEOUT) $(SIMAVR) -m $(MCU) -f 16000000 $<

sim: $(BUILD)/s2r_uno_sim.elf
	$(TIMEOUT) $(SIMAVR) -m $(MCU) -f 16000000 $<

# --- the host test of the protocol code ----------------------------------------------------
$(BUILD)/test_vectors: $(PROTO)/test_vectors.cpp $(PROTO)/s2r_protocol.cpp $(HEADERS) | $(BUILD)
	$(CXX) -std=c++11 -O1 -Wall -Wextra -Werror -I$(PROTO) $(PROTO)/test_vectors.cpp $(PROTO)/s2r_protocol.cpp -o $@

test: $(BUILD)/test_vectors
	$(BUILD)/test_vectors $(PROTO)/vectors.json

# --- an Uno on $(PORT): the Optiboot bootloader at 115200 baud -------------------------------
flash: $(BUILD)/s2r_uno.hex
	$(AVRDUDE) -p m328p -c arduino -P $(PORT) -b 115200 -D -U flash:w:$<:i

$(BUILD) $(BUILD)/run $(BUILD)/sim $(BUILD)/script:
	mkdir -p $@

clean:
	rm -rf $(BUILD)

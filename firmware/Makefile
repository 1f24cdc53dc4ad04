# hmt board firmware (ATmega2560, Arduino Mega 2560) and its simavr test harness.
#   make                      firmware: $(BUILD)/hmt_board.elf and .hex
#   make sim                  the simavr harness: $(BUILD)/hmt_sim (links libsimavr)
#   make flash PORT=/dev/ttyACM0   write the .hex with avrdude through the Mega's bootloader
#   make ide                  copy the sources into hmt_board/ (the Arduino IDE sketch)
#   make BUILD=/tmp/b DEFS=-DPROTOCOL_VERSION=99   a build that speaks another protocol version (tests)
# Needs: apt-get install gcc-avr avr-libc avrdude (flashing) simavr libsimavr-dev (the harness)
BUILD ?= build
DEFS ?=
MCU = atmega2560
F_CPU = 16000000UL
PORT ?= /dev/ttyACM0
CC_AVR ?= avr-gcc
OBJCOPY ?= avr-objcopy
CC ?= cc
SIMAVR_INC ?= /usr/include/simavr

CFLAGS_AVR = -mmcu=$(MCU) -DF_CPU=$(F_CPU) -Os -std=gnu11 -Wall -Wextra -Werror -ffunction-sections \
	-fdata-sections -Wl,--gc-sections $(DEFS)
SRC = src/hmt_board.c
HDR = src/protocol.h

.PHONY: all sim flash size ide clean

all: $(BUILD)/hmt_board.hex

$(BUILD)/hmt_board.elf: $(SRC) $(HDR)
	@mkdir -p $(BUILD)
	$(CC_AVR) $(CFLAGS_AVR) -o $@ $(SRC)

$(BUILD)/hmt_board.hex: $(BUILD)/hmt_board.elf
	$(OBJCOPY) -O ihex -R .eeprom $< $@

sim: $(BUILD)/hmt_sim

$(BUILD)/hmt_sim: sim/harness.c
	@mkdir -p $(BUILD)
	$(CC) -O2 -std=gnu11 -Wall -I$(SIMAVR_INC) -o $@ sim/harness.c -lsimavr -lm

flash: $(BUILD)/hmt_board.hex
	avrdude -p m2560 -c wiring -P $(PORT) -b 115200 -D -U flash:w:$<:i

ide:                    ## copy the sources into the Arduino IDE sketch folder hmt_board/
	cp src/hmt_board.c src/protocol.h hmt_board/

size: $(BUILD)/hmt_board.elf
	avr-size --mcu=$(MCU) -C $<

clean:
	rm -rf $(BUILD)

# triscan turntable firmware for the Arduino Uno (ATmega328P, 16 MHz), avr-libc only.
#
#   make                      build build/triscan.elf and build/triscan.hex (BOARD=cnc_shield)
#   make BOARD=zum            the same for the ZUM BT-328 / ZUM SCAN shield pin map
#   make flash PORT=/dev/ttyACM0
#   make BUILD=DIR            objects, .elf and .hex in DIR (triscan firmware build does
#                             this outside a checkout: the sources may be read-only)
#   make clean
#
# See BOARD.md for the pin maps and PROTOCOL.md for the serial protocol.

BOARD   ?= cnc_shield
PORT    ?= /dev/ttyACM0
MCU     := atmega328p
F_CPU   := 16000000UL
BUILD   := build
TARGET  := $(BUILD)/triscan

CC      := avr-gcc
OBJCOPY := avr-objcopy
SIZE    := avr-size
AVRDUDE := avrdude

ifeq ($(BOARD),cnc_shield)
BOARD_DEF := BOARD_CNC_SHIELD
else ifeq ($(BOARD),zum)
BOARD_DEF := BOARD_ZUM
else
$(error unknown BOARD '$(BOARD)': use cnc_shield or zum)
endif

# simavr's avr_mcu_section.h (tells the simulator the MCU and clock); optional
SIMAVR_INC ?= /usr/include/simavr
EXTRA_CFLAGS ?=
# name reported by ID (and the banner); PROTOCOL.md's example and the host tests use triscan
FW_NAME ?= triscan
SIMAVR_FLAGS := $(if $(wildcard $(SIMAVR_INC)/avr/avr_mcu_section.h),-idirafter $(SIMAVR_INC))

CFLAGS  := -mmcu=$(MCU) -DF_CPU=$(F_CPU) -D$(BOARD_DEF) -DFW_NAME='"$(FW_NAME)"' -Os -std=c11 -Wall -Wextra -Werror \
           -ffunction-sections -fdata-sections $(SIMAVR_FLAGS) -MMD -MP $(EXTRA_CFLAGS)
LDFLAGS := -mmcu=$(MCU) -Wl,--gc-sections -Wl,--undefined=_mmcu,--section-start=.mmcu=0x910000

SRCS := $(wildcard src/*.c)
OBJS := $(patsubst src/%.c,$(BUILD)/%.o,$(SRCS))
STAMP := $(BUILD)/.board-$(BOARD)-$(FW_NAME)

.PHONY: all flash clean size

all: $(TARGET).hex size

$(STAMP):
	@mkdir -p $(BUILD)
	@rm -f $(BUILD)/.board-*
	@touch $@

$(BUILD)/%.o: src/%.c $(STAMP)
	$(CC) $(CFLAGS) -c $< -o $@

$(TARGET).elf: $(OBJS)
	$(CC) $(LDFLAGS) $(OBJS) -o $@

$(TARGET).hex: $(TARGET).elf
	$(OBJCOPY) -O ihex -R .eeprom -R .fuse -R .lock -R .signature -R .mmcu $< $@

size: $(TARGET).elf
	@echo "board: $(BOARD)"
	@$(SIZE) -C --mcu=$(MCU) $< 2>/dev/null | grep -E 'Program|Data' \
	  || $(SIZE) $<

flash: $(TARGET).hex
	$(AVRDUDE) -p m328p -c arduino -b 115200 -P $(PORT) -U flash:w:$(TARGET).hex:i

clean:
	rm -f $(OBJS) $(OBJS:.o=.d) $(TARGET).elf $(TARGET).hex $(BUILD)/.board-*
	-rmdir $(BUILD) 2>/dev/null || true

-include $(OBJS:.o=.d)

# Builds the station board firmware with avr-gcc (Debian: gcc-avr avr-libc).
# Flash a real Arduino Uno:  make flash PORT=/dev/ttyACM0   (needs avrdude)
MCU = atmega328p
F_CPU = 16000000UL
CFLAGS = -mmcu=$(MCU) -DF_CPU=$(F_CPU) -Os -std=gnu99 -Wall -Wextra -Werror -ffunction-sections -fdata-sections
OUT ?= build

all: $(OUT)/cubeqc_fw.hex

$(OUT)/cubeqc_fw.elf: cubeqc_fw.c
	mkdir -p $(OUT)
	avr-gcc $(CFLAGS) -Wl,--gc-sections -o $@ $<
	avr-size $@

$(OUT)/cubeqc_fw.hex: $(OUT)/cubeqc_fw.elf
	avr-objcopy -O ihex -R .eeprom $< $@

flash: $(OUT)/cubeqc_fw.hex
	avrdude -p $(MCU) -c arduino -P $(PORT) -b 115200 -U flash:w:$<:i

clean:
	rm -rf $(OUT)

.PHONY: all flash clean

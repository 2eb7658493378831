# The sperling-arm firmware (Arduino Uno, ATmega328P) and its emulator harness (libsimavr).
# Plain avr-gcc against Debian's Arduino core; no IDE. `make -C firmware` builds both and
# prints the firmware's flash and RAM use; `make -C firmware flash PORT=/dev/ttyACM0` uploads.
#
# Everything is compiled with -Wall -Wextra, the sketch also with -Werror. The one warning of
# the Arduino core itself (unused parameters in new.cpp) is silenced for that file only.

ARDUINO_DIR ?= /usr/share/arduino/hardware/arduino/avr
CORE_DIR    := $(ARDUINO_DIR)/cores/arduino
VARIANT_DIR := $(ARDUINO_DIR)/variants/standard
BUILD       ?= build

MCU     := atmega328p
F_CPU   := 16000000L
BAUD    ?= 500000
# The motor driver's wiring (docs/firmware.md): 0 sign-magnitude (PWM = |v|, direction high for
# v > 0), 1 the thesis's Algorithm 1 (PWM = v or 5 V + v, direction high for v < 0). The
# harness is built for the same wiring.
DRIVER  ?= 0
SKETCH  := sperling_arm
ELF     := $(BUILD)/$(SKETCH).elf
HEX     := $(BUILD)/$(SKETCH).hex
HARNESS := $(BUILD)/avr-harness

AVR_CC  := avr-gcc
AVR_CXX := avr-g++
AVR_AR  := avr-ar
OBJCOPY := avr-objcopy
AVRSIZE := avr-size
CC      ?= cc

DEFS     := -mmcu=$(MCU) -DF_CPU=$(F_CPU) -DARDUINO=10807 -DARDUINO_AVR_UNO -DARDUINO_ARCH_AVR
INCLUDES := -I$(CORE_DIR) -I$(VARIANT_DIR)
COMMON   := -Os -g -ffunction-sections -fdata-sections $(DEFS) $(INCLUDES)
# gcc-avr 5.4 (Debian) does not define DECIMAL_DIG in C++, which WString.cpp needs.
CORE_CXXFLAGS := $(COMMON) -Wall -Wextra -std=gnu++11 -fpermissive -fno-exceptions \
                 -fno-threadsafe-statics -DDECIMAL_DIG=__DECIMAL_DIG__
CORE_CFLAGS   := $(COMMON) -Wall -Wextra -std=gnu11
SKETCH_FLAGS  := $(COMMON) -Wall -Wextra -Werror -std=gnu++11 -fno-exceptions \
                 -fno-threadsafe-statics -DSOFTLAB_BAUD=$(BAUD)UL \
                 -DSOFTLAB_MOTOR_DRIVER=$(DRIVER)
LDFLAGS       := -Os -mmcu=$(MCU) -Wl,--gc-sections

# The harness (a host program): simavr's headers and library, flags passed directly
# (pkg-config for simavr fails without further -dev packages).
SIMAVR_INC ?= /usr/include/simavr
HARNESS_CFLAGS := -O2 -Wall -Wextra -Werror -std=gnu11 -I$(SIMAVR_INC) \
                  -DSOFTLAB_MOTOR_DRIVER=$(DRIVER)
HARNESS_LIBS   := -lsimavr -lm -lutil

CORE_C   := $(wildcard $(CORE_DIR)/*.c)
CORE_CPP := $(wildcard $(CORE_DIR)/*.cpp)
CORE_S   := $(wildcard $(CORE_DIR)/*.S)
CORE_OBJ := $(patsubst $(CORE_DIR)/%,$(BUILD)/core/%.o,$(CORE_C) $(CORE_CPP) $(CORE_S))

.PHONY: all firmware harness size flash clean FORCE

all: firmware harness

firmware: $(ELF) $(HEX) size

harness: $(HARNESS)

size: $(ELF)
	@$(AVRSIZE) $(ELF) | awk 'NR == 2 { \
	  flash = $$1 + $$2; ram = $$2 + $$3; \
	  printf "firmware %s: flash %d of 32256 bytes (%.1f%%), RAM %d of 2048 bytes (%.1f%%) static\n", \
	         "$(ELF)", flash, 100 * flash / 32256, ram, 100 * ram / 2048 }'

$(BUILD)/core/%.c.o: $(CORE_DIR)/%.c | $(BUILD)/core
	$(AVR_CC) $(CORE_CFLAGS) -c $< -o $@

$(BUILD)/core/%.cpp.o: $(CORE_DIR)/%.cpp | $(BUILD)/core
	$(AVR_CXX) $(CORE_CXXFLAGS) -c $< -o $@

$(BUILD)/core/new.cpp.o: CORE_CXXFLAGS += -Wno-unused-parameter

$(BUILD)/core/%.S.o: $(CORE_DIR)/%.S | $(BUILD)/core
	$(AVR_CC) $(COMMON) -x assembler-with-cpp -c $< -o $@

$(BUILD)/core.a: $(CORE_OBJ)
	rm -f $@
	$(AVR_AR) rcs $@ $^

# Rebuild the sketch and the harness when DRIVER changes.
$(BUILD)/driver.stamp: FORCE | $(BUILD)
	@echo $(DRIVER) | cmp -s - $@ || echo $(DRIVER) > $@

FORCE:

$(BUILD)/$(SKETCH).o: $(SKETCH)/$(SKETCH).ino Makefile $(BUILD)/driver.stamp | $(BUILD)
	$(AVR_CXX) $(SKETCH_FLAGS) -x c++ -c $< -o $@

$(ELF): $(BUILD)/$(SKETCH).o $(BUILD)/core.a
	$(AVR_CC) $(LDFLAGS) -o $@ $< $(BUILD)/core.a -lm

$(HEX): $(ELF)
	$(OBJCOPY) -O ihex -R .eeprom $< $@

$(HARNESS): harness/avr_harness.c Makefile $(BUILD)/driver.stamp | $(BUILD)
	$(CC) $(HARNESS_CFLAGS) $< -o $@ $(HARNESS_LIBS)

$(BUILD) $(BUILD)/core:
	mkdir -p $@

PORT ?= /dev/ttyACM0
flash: $(HEX)
	avrdude -p $(MCU) -c arduino -P $(PORT) -b 115200 -D -U flash:w:$(HEX):i

clean:
	rm -rf $(BUILD)

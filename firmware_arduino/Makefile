# E-MASS coil-driver firmware for the Arduino Mega 2560, built with Debian's avr-gcc and arduino-core-avr
# (no Java IDE, no arduino-mk). Targets:
#   make all         build/emass_fw.elf and build/emass_fw.hex
#   make size-check  fails if flash or static RAM exceeds 50% of the ATmega2560's budget
#   make size        prints the figures
#   make clean
# V=1 shows the compiler command lines. The Arduino core is compiled once into build/core/libarduino_core.a; the sketch gets `#include <Arduino.h>`
# prepended like the IDE does; everything links with -flto -Wl,--gc-sections.

SHELL := /bin/bash
AVR_HOME ?= /usr/share/arduino/hardware/arduino/avr
CORE_DIR := $(AVR_HOME)/cores/arduino
VARIANT_DIR := $(AVR_HOME)/variants/mega
PROTO_DIR := ../protocol/cpp
BUILD := build
V ?= 0
Q := $(if $(filter 1,$(V)),,@)

CC := avr-gcc
CXX := avr-g++
AR := avr-gcc-ar
OBJCOPY := avr-objcopy
SIZE := avr-size

# LTO= (empty) builds without link-time optimisation, keeping line numbers for cycle profiles.
LTO ?= -flto
MCU := atmega2560
F_CPU := 16000000L
# ATmega2560: 256 KiB flash of which the stk500v2 bootloader takes 8 KiB (262144 - 8192 = 253952 usable),
# 8 KiB SRAM. Budget: half of each.
FLASH_USABLE := 253952
RAM_TOTAL := 8192
FLASH_BUDGET := $(shell echo $$(( $(FLASH_USABLE) / 2 )))
RAM_BUDGET := $(shell echo $$(( $(RAM_TOTAL) / 2 )))

GIT_HASH := $(shell git -C .. rev-parse HEAD 2>/dev/null || echo 0000000000000000)

COMMON := -mmcu=$(MCU) -DF_CPU=$(F_CPU) -DARDUINO=10819 -DARDUINO_AVR_MEGA2560 -DARDUINO_ARCH_AVR \
          \
          -Os -g $(LTO) -ffunction-sections -fdata-sections -Wall \
          -I$(CORE_DIR) -I$(VARIANT_DIR)
CFLAGS := $(COMMON) -std=gnu11
# DECIMAL_DIG: gcc-avr 5.4's <float.h> hides it in C++ mode, which Debian's WString.cpp needs.
CXXFLAGS := $(COMMON) -std=gnu++11 -fno-exceptions -fno-rtti -fno-threadsafe-statics -DDECIMAL_DIG=__DECIMAL_DIG__
ASFLAGS := $(COMMON) -x assembler-with-cpp
# EXTRA_FLAGS: build options, e.g. EXTRA_FLAGS=-DEMASS_GATE_ACTIVE_LOW=1 (docs/WIRING.md)
EXTRA_FLAGS ?=
OUR_FLAGS := -Wextra -Werror -Wno-missing-field-initializers -Icore -Iarduino -I$(PROTO_DIR) $(EXTRA_FLAGS) \
             -DEMASS_BUILD_HASH=\"$(GIT_HASH)\"
LDFLAGS := -mmcu=$(MCU) -Os $(LTO) $(if $(LTO),-fuse-linker-plugin) -Wl,--gc-sections

CORE_SRC := $(wildcard $(CORE_DIR)/*.c $(CORE_DIR)/*.cpp $(CORE_DIR)/*.S)
CORE_OBJ := $(patsubst $(CORE_DIR)/%,$(BUILD)/core/%.o,$(CORE_SRC))
FW_SRC := $(wildcard core/*.cpp) $(wildcard arduino/*.cpp) $(wildcard $(PROTO_DIR)/*.cpp)
FW_OBJ := $(patsubst %,$(BUILD)/obj/%.o,$(notdir $(FW_SRC))) $(BUILD)/obj/emass_fw.ino.cpp.o
FW_HDR := $(wildcard core/*.h arduino/*.h $(PROTO_DIR)/*.h)

.PHONY: all size size-check clean
all: $(BUILD)/emass_fw.hex

$(BUILD)/core/%.c.o: $(CORE_DIR)/%.c
	@mkdir -p $(@D)
	@echo "  CC   $(notdir $<)"
	$(Q)$(CC) $(CFLAGS) -c $< -o $@
$(BUILD)/core/%.cpp.o: $(CORE_DIR)/%.cpp
	@mkdir -p $(@D)
	@echo "  CXX  core/$(notdir $<)"
	$(Q)$(CXX) $(CXXFLAGS) -c $< -o $@
$(BUILD)/core/%.S.o: $(CORE_DIR)/%.S
	@mkdir -p $(@D)
	@echo "  AS   $(notdir $<)"
	$(Q)$(CC) $(ASFLAGS) -c $< -o $@
$(BUILD)/core/libarduino_core.a: $(CORE_OBJ)
	@rm -f $@
	$(Q)$(AR) rcs $@ $^

vpath %.cpp core arduino $(PROTO_DIR)
$(BUILD)/obj/%.cpp.o: %.cpp $(FW_HDR) Makefile
	@mkdir -p $(@D)
	@echo "  CXX  $(notdir $<)"
	$(Q)$(CXX) $(CXXFLAGS) $(OUR_FLAGS) -c $< -o $@

# The sketch, as the Arduino IDE compiles it: Arduino.h first, line numbers kept.
$(BUILD)/sketch/emass_fw.ino.cpp: arduino/emass_fw.ino
	@mkdir -p $(@D)
	@{ echo '#include <Arduino.h>'; echo '#line 1 "$(abspath $<)"'; cat $<; } > $@
$(BUILD)/obj/emass_fw.ino.cpp.o: $(BUILD)/sketch/emass_fw.ino.cpp $(FW_HDR) Makefile
	@mkdir -p $(@D)
	@echo "  CXX  $(notdir $<)"
	$(Q)$(CXX) $(CXXFLAGS) $(OUR_FLAGS) -c $< -o $@

$(BUILD)/emass_fw.elf: $(FW_OBJ) $(BUILD)/core/libarduino_core.a
	@echo "  LD   $(notdir $@)"
	$(Q)$(CC) $(LDFLAGS) -o $@ $(FW_OBJ) $(BUILD)/core/libarduino_core.a -lm
	@echo "$(GIT_HASH)" > $(BUILD)/build_hash.txt

$(BUILD)/emass_fw.hex: $(BUILD)/emass_fw.elf
	$(Q)$(OBJCOPY) -O ihex -R .eeprom $< $@

# flash = .text + .data (the initial values of .data are stored in flash); static RAM = .data + .bss + .noinit
size: $(BUILD)/emass_fw.elf
	@$(SIZE) -A $< | awk '$$1==".text"{t=$$2} $$1==".data"{d=$$2} $$1==".bss"{b=$$2} $$1==".noinit"{n=$$2} \
	  END{printf "flash_bytes %d\nram_bytes %d\n", t+d, d+b+n}'

size-check: $(BUILD)/emass_fw.elf
	@$(SIZE) -A $< | awk -v fb=$(FLASH_BUDGET) -v rb=$(RAM_BUDGET) -v fu=$(FLASH_USABLE) -v rt=$(RAM_TOTAL) \
	  '$$1==".text"{t=$$2} $$1==".data"{d=$$2} $$1==".bss"{b=$$2} $$1==".noinit"{n=$$2} \
	  END{f=t+d; r=d+b+n; \
	      printf "firmware size: flash %d of %d bytes (%.1f%%, budget %d), static RAM %d of %d bytes (%.1f%%, budget %d)\n", \
	             f, fu, 100*f/fu, fb, r, rt, 100*r/rt, rb; \
	      if (f > fb || r > rb) { print "size-check FAILED: over 50% of the ATmega2560"; exit 1 } }'

clean:
	rm -rf $(BUILD)

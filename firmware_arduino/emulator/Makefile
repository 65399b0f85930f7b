# The simavr-based board emulator: build/emass_emu. Needs libsimavr-dev and libelf-dev.
CC ?= cc
CFLAGS ?= -O2 -g
CFLAGS += -std=gnu11 -Wall -Wextra -Werror -I/usr/include/simavr
LDLIBS := -lsimavr -lelf -lutil
BUILD := build

all: $(BUILD)/emass_emu

$(BUILD)/emass_emu: emass_emu.c Makefile
	@mkdir -p $(BUILD)
	$(CC) $(CFLAGS) -o $@ $< $(LDLIBS)

clean:
	rm -rf $(BUILD)

.PHONY: all clean

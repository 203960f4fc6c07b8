# The pump board's firmware (ATmega328P), its native test library and the simavr harness.
# Built into firmware/build/. `make firmware` at the top level installs the toolchain first.
BUILD := build
CORE := pump/pump_proto.c pump/pump_core.c pump/pump_ctrl.c pump/pump_limits.c
BOARD := pump/main.c
HEADERS := $(wildcard pump/*.h)
MCU := atmega328p
F_CPU := 16000000UL
# The build id: the source's commit (first 32 bits), 0 outside a git checkout.
BUILD_ID ?= $(shell git rev-parse --short=8 HEAD 2>/dev/null || echo 0)
AVR_CFLAGS := -mmcu=$(MCU) -DF_CPU=$(F_CPU) -DBUILD_ID=0x$(BUILD_ID)UL -Os -std=c99 -Wall \
	-Wextra -Werror -ffunction-sections -fdata-sections -Ipump
AVR_LDFLAGS := -Wl,--gc-sections
NATIVE_CFLAGS := -std=c99 -O2 -Wall -Wextra -Werror -fPIC -Ipump
SIMAVR_CFLAGS := $(shell pkg-config --cflags simavr 2>/dev/null || echo -I/usr/include/simavr)
SIMAVR_LIBS := $(shell pkg-config --libs simavr libelf 2>/dev/null || echo -lsimavr -lelf)
# ATmega328P: 32 KiB flash (0.5 KiB of it the Optiboot bootloader), 2 KiB RAM. The build
# fails unless the firmware leaves this much of each free.
FLASH_BYTES := 32256
RAM_BYTES := 2048
MARGIN_PERCENT := 25

.PHONY: all native avr harness clean FORCE
all: native avr harness

native: $(BUILD)/libpumpcore.so
avr: $(BUILD)/pump.elf $(BUILD)/pump.hex $(BUILD)/pump_test.elf
harness: $(BUILD)/pumpsim

$(BUILD):
	mkdir -p $(BUILD)

$(BUILD)/libpumpcore.so: $(CORE) pump/native_shim.c $(HEADERS) | $(BUILD)
	$(CC) $(NATIVE_CFLAGS) -shared -o $@ $(CORE) pump/native_shim.c

# rebuilt when the commit changes (the build id is in the ELF)
$(BUILD)/build_id: FORCE | $(BUILD)
	@echo $(BUILD_ID) | cmp -s - $@ || echo $(BUILD_ID) > $@

$(BUILD)/pump.elf: $(CORE) $(BOARD) $(HEADERS) $(BUILD)/build_id | $(BUILD)
	avr-gcc $(AVR_CFLAGS) $(AVR_LDFLAGS) -o $@ $(CORE) $(BOARD)
	@./size_check.sh $@ $(FLASH_BYTES) $(RAM_BYTES) $(MARGIN_PERCENT)

# The test build: PD2 pulled low hangs the main loop (the watchdog test), nothing else differs.
$(BUILD)/pump_test.elf: $(CORE) $(BOARD) $(HEADERS) $(BUILD)/build_id | $(BUILD)
	avr-gcc $(AVR_CFLAGS) -DPUMP_TEST_HOOKS=1 $(AVR_LDFLAGS) -o $@ $(CORE) $(BOARD)

$(BUILD)/pump.hex: $(BUILD)/pump.elf
	avr-objcopy -O ihex -R .eeprom -R .fuse $< $@

$(BUILD)/pumpsim: harness/pumpsim.c harness/pneumatics.c harness/pneumatics.h pump/pump_proto.c pump/pump_proto.h | $(BUILD)
	$(CC) -std=gnu99 -O2 -Wall -Wextra -Werror $(SIMAVR_CFLAGS) -o $@ harness/pumpsim.c \
		harness/pneumatics.c pump/pump_proto.c $(SIMAVR_LIBS) -lelf -lutil -lm

clean:
	rm -rf $(BUILD)

#!/bin/sh
# Print the ELF's flash and RAM use; fail unless each leaves MARGIN_PERCENT of the part free.
# usage: size_check.sh ELF FLASH_BYTES RAM_BYTES MARGIN_PERCENT
set -eu
elf=$1 flash_max=$2 ram_max=$3 margin=$4
# Berkeley format: text data bss; flash = text + data (initialisers), RAM = data + bss
set -- $(avr-size -B "$elf" | tail -n 1)
text=$1 data=$2 bss=$3
flash=$((text + data)) ram=$((data + bss))
echo "$(basename "$elf"): flash $flash / $flash_max bytes ($((100 * flash / flash_max)) %)," \
    "RAM $ram / $ram_max bytes ($((100 * ram / ram_max)) %, static; the stack uses the rest)"
if [ $((100 * flash)) -gt $(((100 - margin) * flash_max)) ] || \
   [ $((100 * ram)) -gt $(((100 - margin) * ram_max)) ]; then
    echo "$elf: less than $margin % of flash or RAM left" >&2
    exit 1
fi

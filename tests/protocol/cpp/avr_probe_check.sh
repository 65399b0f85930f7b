#!/usr/bin/env bash
# Builds avr_probe.cpp + protocol/cpp for the ATmega2560, runs it under simavr and diffs its output with
# the same probe built for the host (HOST_PROBE). Also reports the linked size and the probe's RAM use.
#   tests/protocol/cpp/avr_probe_check.sh HOST_PROBE OUT_DIR
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
root="$(cd "$here/../../.." && pwd)"
host_probe="$1"
out="$2"
mkdir -p "$out"
for tool in avr-g++ avr-size simavr; do
  command -v "$tool" >/dev/null || { echo "avr_probe_check: $tool not found" >&2; exit 1; }
done

"$root/protocol/cpp/avr_check.sh" "$out/lib" >/dev/null
flags=(-mmcu=atmega2560 -Os -std=gnu++11 -ffunction-sections -fdata-sections -fno-exceptions -fno-rtti
       -fno-threadsafe-statics -Wall -Wextra -Werror -I"$root/protocol/cpp")
avr-g++ "${flags[@]}" -Wl,--gc-sections "$here/avr_probe.cpp" "$out/lib/libemass_protocol_avr.a" -o "$out/avr_probe.elf"
echo "linked probe (every message struct, both decoder directions, encoder, CRC):"
avr-size "$out/avr_probe.elf"
# The decoder object's size on the target, read from the symbol table.
dec_size_hex="$(avr-nm -S -C "$out/avr_probe.elf" | awk '/g_link_decoder/ {print $2}')"
echo "sizeof(FrameDecoder) on atmega2560: $((16#${dec_size_hex:-0})) bytes" 

"$host_probe" > "$out/host.txt"
# simavr prints UART lines as ESC[32m<line>.ESC[0m (the newline shown as '.'); strip that decoration.
timeout 120 simavr -m atmega2560 -f 16000000 "$out/avr_probe.elf" 2>&1 \
  | sed -e 's/\x1b\[[0-9;]*m//g' | grep -v '^Loaded ' | sed -e 's/\.$//' | grep -v '^$' > "$out/avr.txt" || true
if diff -u "$out/host.txt" "$out/avr.txt"; then
  echo "avr_probe_check: host and atmega2560 outputs identical ($(wc -l < "$out/host.txt") lines)"
  tail -1 "$out/avr.txt" | grep -q "probe PASS"
else
  echo "avr_probe_check: FAIL: host and atmega2560 differ" >&2
  exit 1
fi

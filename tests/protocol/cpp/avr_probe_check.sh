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
grep '^info ' "$out/avr.txt" > "$out/avr_info.txt" || true
sed -i '/^info /d' "$out/avr.txt"
if diff -u "$out/host.txt" "$out/avr.txt"; then
  echo "avr_probe_check: host and atmega2560 outputs identical ($(wc -l < "$out/host.txt") lines)"
  tail -1 "$out/avr.txt" | grep -q "probe PASS"
  # Cycle figures measured on the target (16 MHz); written as JSON next to the probe output.
  declare -A v
  while read -r _ name hex; do v[$name]=$((16#$hex)); done < "$out/avr_info.txt"
  [ "${v[stream_frames]:-0}" -gt 0 ] || { echo "avr_probe_check: no timing figures from the target" >&2; exit 1; }
  awk -v f="${v[stream_frames]}" -v b="${v[stream_bytes]}" -v d="${v[stream_decode_cycles]}" \
      -v e="${v[stream_encode_cycles]}" -v mp="${v[stream_max_push_cycles]}" -v mf="${v[max_frame_decode_cycles]}" \
      -v mw="${v[max_frame_worst_push_cycles]}" -v mb="${v[max_frame_bytes]}" -v crc="${v[crc_100_bytes_cycles]}" \
      -v sz="${v[sizeof_frame_decoder]}" -v text="$(avr-size "$out/avr_probe.elf" | awk 'NR==2{print $1}')" '
    BEGIN {
      printf "atmega2560 @16 MHz: decode %.1f cycles/byte (%.1f us/frame of %d-byte gate/tilt frames), encode %.0f cycles/frame\n", d/b, d/f/16, b/f, e/f
      printf "atmega2560 @16 MHz: worst single push() %d cycles (%.1f us: delimiter of a %d-byte frame), CRC of 100 bytes %d cycles\n", mw, mw/16, mb, crc
      printf "{\"mcu\": \"atmega2560\", \"f_cpu_hz\": 16000000, \"decode_cycles_per_byte\": %.2f, \"decode_us_per_frame\": %.2f, \"encode_cycles_per_frame\": %.1f, \"stream_max_push_cycles\": %d, \"max_frame_worst_push_cycles\": %d, \"max_frame_decode_cycles\": %d, \"crc_100_bytes_cycles\": %d, \"sizeof_frame_decoder\": %d, \"probe_text_bytes\": %d}\n", d/b, d/f/16, e/f, mp, mw, mf, crc, sz, text > "/dev/stderr"
    }' 2> "$out/avr_figures.json"
  echo "figures: $out/avr_figures.json"
else
  echo "avr_probe_check: FAIL: host and atmega2560 differ" >&2
  exit 1
fi

#!/usr/bin/env bash
# Compiles protocol/cpp for the ATmega2560 exactly as the firmware does and reports its size.
#   protocol/cpp/avr_check.sh [OUT_DIR]      (default build/avr-protocol; run by ctest as protocol_cpp_avr_build)
# Fails if a source does not compile warning-free, if the library needs static RAM (.data/.bss: its tables
# belong in flash), or if its code exceeds FLASH_BUDGET bytes.
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
out="${1:-$here/../../build/avr-protocol}"
FLASH_BUDGET="${FLASH_BUDGET:-9216}"  # 7.9 KB with the COIL_RECORD writer and reader (SPEC 3.2.1)
CXX="${AVR_CXX:-avr-g++}"
mkdir -p "$out"

if ! command -v "$CXX" >/dev/null; then
  echo "avr_check: $CXX not found (apt-get install gcc-avr avr-libc)" >&2
  exit 1
fi

flags=(-mmcu=atmega2560 -Os -std=gnu++11 -ffunction-sections -fdata-sections
       -fno-exceptions -fno-rtti -fno-threadsafe-statics -Wall -Wextra -Werror -I"$here")
objs=()
for src in "$here"/*.cpp; do
  obj="$out/$(basename "${src%.cpp}").o"
  "$CXX" "${flags[@]}" -c "$src" -o "$obj"
  objs+=("$obj")
done
rm -f "$out/libemass_protocol_avr.a"
avr-ar rcs "$out/libemass_protocol_avr.a" "${objs[@]}"

echo "avr-g++ $("$CXX" -dumpversion) ${flags[*]}"
avr-size -t "${objs[@]}" | tee "$out/size.txt"
read -r text data bss _ < <(tail -1 "$out/size.txt")
echo "protocol/cpp on atmega2560: ${text} bytes of code before --gc-sections (budget ${FLASH_BUDGET}), ${data} data, ${bss} bss"
if [ "$data" -ne 0 ] || [ "$bss" -ne 0 ]; then
  echo "avr_check: FAIL: the library uses static RAM (${data} data + ${bss} bss bytes)" >&2
  exit 1
fi
if [ "$text" -gt "$FLASH_BUDGET" ]; then
  echo "avr_check: FAIL: ${text} bytes of code exceed the budget of ${FLASH_BUDGET}" >&2
  exit 1
fi
echo "avr_check: OK"

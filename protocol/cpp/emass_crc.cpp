// CRC-16/XMODEM (SPEC section 2): poly 0x1021, init 0x0000, no reflection, no xorout.
#include "emass_frame.h"

#ifdef __AVR__
#include <util/crc16.h>
#endif

namespace emass {

// Byte-wise form without a table (no flash/RAM cost), algebraically identical to shifting the 8 bits through
// poly 0x1021; it is the C equivalent avr-libc documents for _crc_xmodem_update.
uint16_t crc16_update_portable(uint16_t crc, uint8_t byte) {
  crc = static_cast<uint16_t>((crc >> 8) | (crc << 8));
  crc ^= byte;
  crc ^= static_cast<uint16_t>((crc & 0xFF) >> 4);
  crc ^= static_cast<uint16_t>(crc << 12);
  crc ^= static_cast<uint16_t>((crc & 0xFF) << 5);
  return crc;
}

namespace {
// Inlined into both entry points so that crc16() has no call per byte (the decoder's delimiter cost).
inline uint16_t update(uint16_t crc, uint8_t byte) {
#ifdef __AVR__
  return _crc_xmodem_update(crc, byte);  // inline assembly from avr-libc
#else
  return crc16_update_portable(crc, byte);
#endif
}
}  // namespace

uint16_t crc16_update(uint16_t crc, uint8_t byte) { return update(crc, byte); }

#ifdef __AVR__
// -Os keeps avr-libc's inline function out of line (a call per byte, ~10 of ~42 cycles): flatten it in.
__attribute__((flatten))
#endif
uint16_t crc16(const uint8_t* data, size_t len) {
  uint16_t crc = 0;
  for (size_t i = 0; i < len; ++i) crc = update(crc, data[i]);
  return crc;
}

}  // namespace emass

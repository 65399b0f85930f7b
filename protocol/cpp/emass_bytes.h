// Little-endian byte packing by explicit shifts (internal to protocol/cpp; also usable by the firmware).
#ifndef EMASS_BYTES_H
#define EMASS_BYTES_H

#include <stdint.h>
#include <string.h>

namespace emass {

inline void put_u16(uint8_t* p, uint16_t v) {
  p[0] = static_cast<uint8_t>(v);
  p[1] = static_cast<uint8_t>(v >> 8);
}
inline void put_u32(uint8_t* p, uint32_t v) {
  p[0] = static_cast<uint8_t>(v);
  p[1] = static_cast<uint8_t>(v >> 8);
  p[2] = static_cast<uint8_t>(v >> 16);
  p[3] = static_cast<uint8_t>(v >> 24);
}
inline void put_i16(uint8_t* p, int16_t v) { put_u16(p, static_cast<uint16_t>(v)); }
// binary32 bits of a float (float is IEEE-754 binary32 on AVR and on every host we build for); memcpy of
// one scalar is the well-defined way to reinterpret it.
inline void put_f32(uint8_t* p, float v) {
  uint32_t bits;
  memcpy(&bits, &v, sizeof bits);
  put_u32(p, bits);
}

inline uint16_t get_u16(const uint8_t* p) { return static_cast<uint16_t>(p[0] | (p[1] << 8)); }
inline uint32_t get_u32(const uint8_t* p) {
  return static_cast<uint32_t>(p[0]) | (static_cast<uint32_t>(p[1]) << 8) |
         (static_cast<uint32_t>(p[2]) << 16) | (static_cast<uint32_t>(p[3]) << 24);
}
inline int16_t get_i16(const uint8_t* p) { return static_cast<int16_t>(get_u16(p)); }
inline float get_f32(const uint8_t* p) {
  uint32_t bits = get_u32(p);
  float v;
  memcpy(&v, &bits, sizeof v);
  return v;
}

inline uint8_t popcount32(uint32_t v) {
  uint8_t n = 0;
  while (v) {
    v &= v - 1;
    ++n;
  }
  return n;
}

typedef char emass_float_is_binary32[sizeof(float) == 4 ? 1 : -1];

}  // namespace emass

#endif  // EMASS_BYTES_H

// Geometry of the mechanism in the firmware's fixed-point units (ARCHITECTURE.md "Conventions of the paper").
//
// Angles are int32_t in units of 1e-4 degree ("e4"): a full turn is 3,600,000, a coil pitch of 11.25 degrees is
// exactly 112,500 and the wire's centidegrees are e4 / 100. Integers instead of float because the ATmega2560 has
// no FPU: a soft-float add costs ~100 cycles, an int32 add 4, and the main loop must stay under 4,000 cycles.
// Velocities are int32_t centidegrees per second, times are uint32_t microseconds (SPEC section 5).
#ifndef EMASS_FW_GEOMETRY_H
#define EMASS_FW_GEOMETRY_H

#include <stdint.h>

namespace emass {
namespace fw {

const uint8_t kCoils = 32;  // coil index i (paper coil i+1) centred at i * 11.25 degrees
const uint8_t kGates = 32;  // gate g between coil g and coil g+1, at g * 11.25 + 5.625 degrees
const uint8_t kMagnets = 2;

const int32_t kTurn = 3600000;       // 360 degrees
const int32_t kHalfTurn = 1800000;   // 180 degrees
const int32_t kPitch = 112500;       // 11.25 degrees between coil centres (Section 3.3.1)
const int32_t kHalfPitch = 56250;    // a gate sits half a pitch after its coil
// Half the magnet body: 30 mm at r = 0.2 m is 0.15 rad = 8.5944 degrees of arc, half of it 4.2972 degrees.
const int32_t kHalfBody = 42972;
// A magnet whose centre is in a slot (coil centre +- this) blocks no gate: 5.625 - 4.2972 = 1.3278 degrees.
const int32_t kSlotHalfWidth = kHalfPitch - kHalfBody;

// Polarity of each magnet along the tube (ARCHITECTURE.md): like poles face each other, so a positive coil
// current attracts magnet 1 (+1) to the coil centre and pushes magnet 2 (-1) away from it.
const int8_t kPolarity[kMagnets] = {+1, -1};

// Angle in [0, kTurn). Subtraction instead of %: a 32-bit division costs ~600 cycles on the AVR, and every
// angle passes through here; the inputs are within a few turns, so the loops run at most a few times.
inline int32_t wrap(int32_t a) {
  while (a >= kTurn) a -= kTurn;
  while (a < 0) a += kTurn;
  return a;
}

// Shortest signed arc a - b in (-180, 180] degrees; a and b may be any int32 angles within +-2 turns.
inline int32_t diff(int32_t a, int32_t b) {
  int32_t d = wrap(a - b);
  return d > kHalfTurn ? d - kTurn : d;
}

// Centre of coil `coil`: a table instead of c * 112500, which is a libgcc call on the AVR.
int32_t coil_angle(uint8_t coil);
// (the coil table plus half a pitch: a multiplication by kPitch is a 32-bit libgcc call on the AVR)
inline int32_t gate_angle(uint8_t gate) { return coil_angle(gate) + kHalfPitch; }

// floor(a / kPitch) for a in [0, 64 pitches), by binary search with additions only: a 32-bit division
// (~600 cycles) or multiplication (a libgcc call) on the AVR would cost far more.
inline uint8_t pitches_in(int32_t a) {
  uint8_t k = 0;
  int32_t base = 0;
  if (a >= base + 32 * kPitch) { base += 32 * kPitch; k = static_cast<uint8_t>(k + 32); }
  if (a >= base + 16 * kPitch) { base += 16 * kPitch; k = static_cast<uint8_t>(k + 16); }
  if (a >= base + 8 * kPitch) { base += 8 * kPitch; k = static_cast<uint8_t>(k + 8); }
  if (a >= base + 4 * kPitch) { base += 4 * kPitch; k = static_cast<uint8_t>(k + 4); }
  if (a >= base + 2 * kPitch) { base += 2 * kPitch; k = static_cast<uint8_t>(k + 2); }
  if (a >= base + kPitch) k = static_cast<uint8_t>(k + 1);
  return k;
}

// Bit i of a 32-bit mask without a variable-count 32-bit shift (the AVR shifts one bit per instruction).
__attribute__((always_inline)) inline uint32_t bit32(uint8_t i) {
  uint8_t b = static_cast<uint8_t>(1u << (i & 7));
  switch ((i >> 3) & 3) {
    case 0: return b;
    case 1: return static_cast<uint32_t>(b) << 8;
    case 2: return static_cast<uint32_t>(b) << 16;
    default: return static_cast<uint32_t>(b) << 24;
  }
}
inline bool test32(uint32_t mask, uint8_t i) { return (mask & bit32(i)) != 0; }

// Index of the lowest set bit of a non-zero mask, which it clears: loops over a mask's set bits cost per set
// bit (a handful of coils or gates), not 32 passes of 32-bit shifts and tests (the main-loop budget).
inline uint8_t pop_lowest(uint32_t* mask) {
  uint32_t m = *mask;
  uint8_t base = 0;
  uint8_t b = static_cast<uint8_t>(m);
  if (!b) {
    base = 8;
    b = static_cast<uint8_t>(m >> 8);
    if (!b) {
      base = 16;
      b = static_cast<uint8_t>(m >> 16);
      if (!b) {
        base = 24;
        b = static_cast<uint8_t>(m >> 24);
      }
    }
  }
  while (!(b & 1)) {
    b = static_cast<uint8_t>(b >> 1);
    ++base;
  }
  *mask = m & (m - 1);
  return base;
}

// Coil whose slot (between gates coil-1 and coil) contains angle a.
inline uint8_t slot_of(int32_t a) { return static_cast<uint8_t>(pitches_in(wrap(a) + kHalfPitch) & (kCoils - 1)); }

inline int32_t abs32(int32_t v) { return v < 0 ? -v : v; }
inline int32_t clamp32(int32_t v, int32_t lo, int32_t hi) { return v < lo ? lo : (v > hi ? hi : v); }

// x / 100 rounded to nearest, for 0 <= x < 2^22, without a division (~600 cycles on the AVR): an estimate
// by multiply-shift, corrected by at most a few steps of 100.
inline uint32_t div100_round(uint32_t x) {
  uint32_t q = ((x >> 4) * 5243u) >> 15;  // (x / 16) * 0.16, within a few units of x / 100
  int32_t r = static_cast<int32_t>(x) - static_cast<int32_t>((q << 6) + (q << 5) + (q << 2));  // x - 100 q
  while (r >= 100) {
    ++q;
    r -= 100;
  }
  while (r < 0) {
    --q;
    r += 100;
  }
  return r >= 50 ? q + 1 : q;
}

// Centidegrees on the wire (u16, 0..35999) <-> e4.
inline uint16_t to_cdeg(int32_t a) {
  uint32_t c = div100_round(static_cast<uint32_t>(wrap(a)));
  return static_cast<uint16_t>(c >= 36000 ? c - 36000 : c);
}
inline int32_t from_cdeg(uint16_t cdeg) { return static_cast<int32_t>(cdeg) * 100; }

// Wrap-safe time difference a - b (SPEC section 5).
inline int32_t dt_us(uint32_t a, uint32_t b) { return static_cast<int32_t>(a - b); }

}  // namespace fw
}  // namespace emass

#endif  // EMASS_FW_GEOMETRY_H

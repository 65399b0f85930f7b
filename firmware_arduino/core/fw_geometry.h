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

// Angle in [0, kTurn).
inline int32_t wrap(int32_t a) {
  a %= kTurn;
  return a < 0 ? a + kTurn : a;
}

// Shortest signed arc a - b in (-180, 180] degrees; a and b may be any int32 angles within +-2 turns.
inline int32_t diff(int32_t a, int32_t b) {
  int32_t d = wrap(a - b);
  return d > kHalfTurn ? d - kTurn : d;
}

inline int32_t coil_angle(uint8_t coil) { return static_cast<int32_t>(coil % kCoils) * kPitch; }
inline int32_t gate_angle(uint8_t gate) { return static_cast<int32_t>(gate % kGates) * kPitch + kHalfPitch; }

// Coil whose slot (between gates coil-1 and coil) contains angle a.
inline uint8_t slot_of(int32_t a) {
  return static_cast<uint8_t>(((wrap(a) + kHalfPitch) / kPitch) % kCoils);
}

inline int32_t abs32(int32_t v) { return v < 0 ? -v : v; }
inline int32_t clamp32(int32_t v, int32_t lo, int32_t hi) { return v < lo ? lo : (v > hi ? hi : v); }

// Centidegrees on the wire (u16, 0..35999) <-> e4.
inline uint16_t to_cdeg(int32_t a) { return static_cast<uint16_t>(((wrap(a) + 50) / 100) % 36000); }
inline int32_t from_cdeg(uint16_t cdeg) { return static_cast<int32_t>(cdeg) * 100; }

// Wrap-safe time difference a - b (SPEC section 5).
inline int32_t dt_us(uint32_t a, uint32_t b) { return static_cast<int32_t>(a - b); }

}  // namespace fw
}  // namespace emass

#endif  // EMASS_FW_GEOMETRY_H

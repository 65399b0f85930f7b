#include "fw_tilt.h"

namespace emass {
namespace fw {

namespace {

// atan(z) for z in [0, 1] (Q15) in centidegrees: 45 z + z (1 - z) (14.02 + 3.80 z) degrees, the
// degree form of atan(z) ~ pi/4 z - z (z - 1)(0.2447 + 0.0663 z) (max error 0.0015 rad).
int32_t atan_unit_cdeg(int32_t z) {
  int32_t t1 = (4500 * z + 16384) >> 15;
  int32_t w = (z * (32768 - z)) >> 15;  // z (1 - z), Q15
  int32_t inner = 1402 + ((380 * z) >> 15);
  int32_t t2 = (w * inner + 16384) >> 15;
  return t1 + t2;
}

// floor(num * 2^15 / den) for 0 <= num <= den <= 32767, den > 0: the ratio's 15 fraction bits by long
// division in 16-bit steps (the same value as the 32-bit division, at a fifth of its cost on the AVR).
int32_t ratio_q15(uint16_t num, uint16_t den) {
  if (num >= den) return 32768;
  uint16_t r = num, q = 0;
  for (uint8_t i = 0; i < 15; ++i) {
    r = static_cast<uint16_t>(r << 1);  // r < den <= 32767: no overflow
    q = static_cast<uint16_t>(q << 1);
    if (r >= den) {
      r = static_cast<uint16_t>(r - den);
      q = static_cast<uint16_t>(q | 1);
    }
  }
  return q;
}

}  // namespace

int16_t atan2_cdeg(int32_t y, int32_t x) {
  if (x == 0 && y == 0) return 0;
  // scale down so that (value << 15) fits 32 bits
  while (x > 32767 || x < -32767 || y > 32767 || y < -32767) {
    x /= 2;
    y /= 2;
  }
  int32_t ax = x < 0 ? -x : x;
  int32_t ay = y < 0 ? -y : y;
  int32_t a;
  if (ay <= ax) {
    a = atan_unit_cdeg(ratio_q15(static_cast<uint16_t>(ay), static_cast<uint16_t>(ax)));
  } else {
    a = 9000 - atan_unit_cdeg(ratio_q15(static_cast<uint16_t>(ax), static_cast<uint16_t>(ay)));
  }
  if (x < 0) a = 18000 - a;
  if (y < 0) a = -a;
  if (a <= -18000) a += 36000;
  return static_cast<int16_t>(a);
}

uint32_t isqrt32(uint32_t v) {
  uint32_t r = 0;
  uint32_t bit = 1ul << 30;
  while (bit > v) bit >>= 2;
  while (bit) {
    if (v >= r + bit) {
      v -= r + bit;
      r = (r >> 1) + bit;
    } else {
      r >>= 1;
    }
    bit >>= 2;
  }
  return r;
}

void Tilt::feed(int16_t ax, int16_t ay, int16_t az, uint32_t time_us) {
  ax_ = ax;
  ay_ = ay;
  az_ = az;
  sample_time_us_ = time_us;
  stage_ = 1;
}

bool Tilt::work() {
  if (stage_ == 1) {
    pending_roll_ = atan2_cdeg(ay_, az_);
    stage_ = 2;
    return false;
  }
  if (stage_ == 2) {
    uint32_t yz = static_cast<uint32_t>(static_cast<int32_t>(ay_) * ay_) +
                  static_cast<uint32_t>(static_cast<int32_t>(az_) * az_);
    pitch_cdeg_ = atan2_cdeg(-static_cast<int32_t>(ax_), static_cast<int32_t>(isqrt32(yz)));
    roll_cdeg_ = pending_roll_;
    time_us_ = sample_time_us_;
    stage_ = 0;
    ready_ = true;
    return true;
  }
  return false;
}

}  // namespace fw
}  // namespace emass

#include "fw_tilt.h"

#ifdef __AVR__
#include <avr/pgmspace.h>
#define EMASS_TILT_PROGMEM PROGMEM
#else
#define EMASS_TILT_PROGMEM
#endif

namespace emass {
namespace fw {

namespace {

// atan(k / 64) in eighths of a centidegree, k = 0..64 (in flash on the AVR).
const uint16_t kAtanTable[65] EMASS_TILT_PROGMEM = {
    0, 716, 1432, 2147, 2861, 3574, 4285, 4994, 5700, 6404,
    7105, 7802, 8496, 9186, 9871, 10552, 11229, 11901, 12567, 13228,
    13883, 14533, 15176, 15814, 16445, 17069, 17688, 18299, 18904, 19501,
    20092, 20676, 21252, 21821, 22384, 22939, 23486, 24027, 24560, 25086,
    25604, 26116, 26620, 27117, 27607, 28090, 28565, 29034, 29496, 29951,
    30399, 30840, 31275, 31703, 32125, 32540, 32949, 33351, 33748, 34138,
    34522, 34900, 35272, 35639, 36000,
};

uint16_t atan_table(uint8_t k) {
#ifdef __AVR__
  return pgm_read_word(&kAtanTable[k]);
#else
  return kAtanTable[k];
#endif
}

// atan(z) for z in [0, 1] (Q15) in centidegrees, interpolated in the table: within 0.002 deg of atan
// (h^2 max|atan''| / 8 with h = 1/64) before the rounding to a centidegree. (A polynomial of the same cost
// was 0.09 deg off at 5 deg, a 2 % error in the scale of the tilt, which biased the pendulum's
// identification from the TILT_SAMPLE stream.)
int32_t atan_unit_cdeg(int32_t z) {
  const uint8_t k = static_cast<uint8_t>(z >> 9);  // 0..64
  if (k >= 64) return 4500;
  const int32_t frac = z & 511;
  const int32_t lo = atan_table(k);
  const int32_t hi = atan_table(static_cast<uint8_t>(k + 1));
  const int32_t v = lo + (((hi - lo) * frac + 256) >> 9);
  return (v + 4) >> 3;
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

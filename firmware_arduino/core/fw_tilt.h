// Tilt (roll, pitch) from the MPU-6050's accelerometer, in integers.
//
// Axes (docs/WIRING.md): the IMU is mounted with its x axis towards the paper's 90 degree direction (x) and its
// y axis towards 0 degrees (y), z up. Roll is the rotation about x, pitch about y, right-handed (SPEC 3.2):
//   roll = atan2(a_y, a_z),  pitch = atan2(-a_x, sqrt(a_y^2 + a_z^2)).
// atan2 is a polynomial approximation (max error 0.09 degrees, below the accelerometer's noise), split so
// that one work() call computes one angle: each stays well inside the main loop's cycle budget.
#ifndef EMASS_FW_TILT_H
#define EMASS_FW_TILT_H

#include <stdint.h>

namespace emass {
namespace fw {

// atan2(y, x) in centidegrees, (-18000, 18000]; 0 for (0, 0).
int16_t atan2_cdeg(int32_t y, int32_t x);
uint32_t isqrt32(uint32_t v);

class Tilt {
 public:
  Tilt() : stage_(0), ready_(false), roll_cdeg_(0), pitch_cdeg_(0), tare_roll_(0), tare_pitch_(0) {}

  // A new raw accelerometer sample (any consistent scale); starts a computation.
  void feed(int16_t ax, int16_t ay, int16_t az, uint32_t time_us);
  // Does one step of the computation; returns true when a (roll, pitch) pair has just been completed.
  bool work();

  bool ready() const { return ready_; }  // at least one pair computed
  bool pending() const { return stage_ != 0; }  // work() has an angle to compute
  int16_t roll_cdeg() const { return static_cast<int16_t>(roll_cdeg_ - tare_roll_); }
  int16_t pitch_cdeg() const { return static_cast<int16_t>(pitch_cdeg_ - tare_pitch_); }
  uint32_t time_us() const { return time_us_; }
  // The current attitude becomes zero (TARE_TILT).
  void tare() {
    tare_roll_ = roll_cdeg_;
    tare_pitch_ = pitch_cdeg_;
  }

 private:
  uint8_t stage_;  // 0 idle, 1 roll pending, 2 pitch pending
  bool ready_;
  int16_t ax_, ay_, az_;
  uint32_t time_us_, sample_time_us_;
  int16_t roll_cdeg_, pitch_cdeg_;
  int16_t tare_roll_, tare_pitch_;
  int16_t pending_roll_;
};

}  // namespace fw
}  // namespace emass

#endif  // EMASS_FW_TILT_H

// Per-coil safety limits: continuous on-time, duty (thermal) budget and coils on at once.
//
// Duty: a token bucket per coil approximates "on for at most COIL_DUTY_LIMIT (D) of any DUTY_WINDOW_S (W)".
// While a coil is on its bucket fills at (1 - D), while off it drains at D, and it may hold D * (1 - D) * W:
// a cold coil may stay on for D * W (the window's whole budget in one burst) and, over any long run, for
// no more than the fraction D of the time. Integer microseconds, 32 additions per 1 ms tick, no division.
#ifndef EMASS_FW_COIL_GUARD_H
#define EMASS_FW_COIL_GUARD_H

#include <stdint.h>

#include "fw_geometry.h"
#include "fw_params.h"

namespace emass {
namespace fw {

class CoilGuard {
 public:
  CoilGuard() { reset(0); }

  void reset(uint32_t now_us);

  // Records which coils are now energised (call on every change of the outputs), with each newly
  // energised coil's own maximum on-time (0 = COIL_MAX_ON_S).
  void set_energised(uint32_t energised, uint32_t now_us, const uint32_t* max_on_us);

  // Accounts the time since the last tick. Returns a FAULT code (kFaultCoilOnTime, kFaultOverTemperature)
  // and sets *coil if a limit is exceeded (the first one), else 0.
  uint8_t tick(uint32_t now_us, const Params& p, uint8_t* coil);

  // The same in pieces, so that a tick with many warm coils (a law that commutes along the tube warms a
  // dozen) is not one long main-loop pass: begin_tick() starts accounting the time since the last tick,
  // each step() accounts the next kCoilsPerStep coils (returns a FAULT code and *coil, or 0), pending()
  // while coils of the tick are left.
  static const uint8_t kCoilsPerStep = 6;
  void begin_tick(uint32_t now_us, const Params& p);
  uint8_t step(const Params& p, uint8_t* coil);
  bool pending() const { return todo_ != 0; }

  // True if the duty budget of `coil` lets it be switched on now (a manual SET_COIL is refused otherwise).
  bool duty_available(uint8_t coil, const Params& p) const;

  uint32_t heat_us(uint8_t coil) const { return heat_us_[coil]; }
  static uint32_t capacity_us(const Params& p);

 private:
  uint32_t energised_;
  uint32_t last_tick_us_;
  uint32_t on_since_us_[kCoils];
  uint32_t max_on_us_[kCoils];
  uint32_t heat_us_[kCoils];
  uint32_t warm_;  // coils with heat left in their bucket
  // the tick being accounted
  uint32_t todo_;  // coils still to account
  uint32_t tick_us_;
  uint32_t fill_, drain_;
};

}  // namespace fw
}  // namespace emass

#endif  // EMASS_FW_COIL_GUARD_H

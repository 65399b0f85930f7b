// Per-coil safety limits: continuous on-time, duty (thermal) budget and coils on at once.
//
// Duty: a token bucket per coil approximates "on for at most COIL_DUTY_LIMIT (D) of any DUTY_WINDOW_S (W)".
// While a coil is on its bucket fills at (1 - D), while off it drains at D, and it may hold D * (1 - D) * W:
// a cold coil may stay on for D * W (the window's whole budget in one burst) and, over any long run, for
// no more than the fraction D of the time. The 1 ms tick accounts the energised coils only (a handful); an
// off coil's bucket is drained when it is next looked at (switched on, or asked for by SET_COIL), from the
// time it went off: a law that commutes along the tube warms a dozen coils, which cost nothing while off.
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
  void set_energised(uint32_t energised, uint32_t now_us, const uint32_t* max_on_us, const Params& p);

  // Accounts the energised coils for the time since the last tick. Returns a FAULT code
  // (kFaultCoilOnTime, kFaultOverTemperature) and sets *coil if a limit is exceeded (the first), else 0.
  uint8_t tick(uint32_t now_us, const Params& p, uint8_t* coil);

  // True if the duty budget of `coil` lets it be switched on at now_us (a manual SET_COIL is refused
  // otherwise).
  bool duty_available(uint8_t coil, const Params& p, uint32_t now_us) const;

  // The bucket of `coil` at now_us.
  uint32_t heat_us(uint8_t coil, const Params& p, uint32_t now_us) const;
  static uint32_t capacity_us(const Params& p);

 private:
  // What a bucket loses at duty limit D while off for dt (floor: a conservative guard keeps heat).
  static uint32_t drained_us(uint32_t dt_us, const Params& p);

  uint32_t energised_;
  uint32_t last_tick_us_;
  uint32_t on_since_us_[kCoils];  // energised coils: since when; off coils: when they went off
  uint32_t max_on_us_[kCoils];
  uint32_t heat_us_[kCoils];      // off coils: the bucket when they went off
};

}  // namespace fw
}  // namespace emass

#endif  // EMASS_FW_COIL_GUARD_H

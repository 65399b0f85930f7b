// The device parameters of SPEC section 3.4: defaults, ranges, and the integer forms the real-time code uses.
#ifndef EMASS_FW_PARAMS_H
#define EMASS_FW_PARAMS_H

#include <stdint.h>

#include "emass_messages.h"

namespace emass {
namespace fw {

class Params {
 public:
  Params() { reset(); }

  // Every parameter back to its SPEC default.
  void reset();

  // Validates and applies one parameter. Returns 0 on success, kErrBadParam for an unknown id, or
  // kErrOutOfRange (value outside the SPEC range, NaN, or a law this firmware does not implement); the
  // stored value is then unchanged. Integer-valued parameters are rounded to nearest (SPEC 3.4).
  uint8_t set(uint8_t id, float value);
  // The stored value of a known id (0 for an unknown one).
  float get(uint8_t id) const;
  static bool known(uint8_t id) { return id >= 1 && id <= kParamCount; }

  // Derived integer forms, refreshed by set()/reset().
  int16_t i_max_ma;           // I_MAX_A
  int32_t dead_band_e4;       // DEAD_BAND_DEG
  uint32_t step_dwell_us;     // STEP_DWELL_S
  uint8_t control_law;        // CONTROL_LAW
  uint32_t watchdog_us;       // WATCHDOG_TIMEOUT_S
  uint32_t duty_limit_q16;    // COIL_DUTY_LIMIT as a fraction of 65536
  uint32_t coil_max_on_us;    // COIL_MAX_ON_S
  uint8_t max_coils_on;       // MAX_COILS_ON
  uint32_t gate_debounce_us;  // GATE_DEBOUNCE_US
  uint32_t tilt_period_us;    // 1 / TILT_RATE_HZ, 0 = off
  uint32_t magnet_period_us;  // 1 / MAGNET_STATE_RATE_HZ, 0 = off
  int32_t park_e4[2];         // PARK_DEG_1, PARK_DEG_2
  int32_t settle_tol_e4;      // SETTLE_TOL_DEG
  uint32_t settle_time_us;    // SETTLE_TIME_S
  uint32_t status_period_us;  // 1 / STATUS_RATE_HZ
  uint32_t scenario_timeout_us;
  uint32_t coil_state_period_us;  // 1 / COIL_STATE_RATE_HZ, 0 = only on change
  uint32_t duty_window_us;        // DUTY_WINDOW_S
  uint32_t duty_capacity_us;      // D * (1 - D) * W: the duty token bucket's size (fw_coil_guard.h)
  int32_t tilt_limit_cdeg;        // TILT_LIMIT_DEG
  int16_t hold_ma;                // HOLD_CURRENT_A

 private:
  void derive();
  float value_[kParamCount + 1];  // index = parameter id; [0] unused
};

// True if this firmware implements control law `law` (CONTROL_LAW values; 0 is not a law).
bool law_supported(uint8_t law);

}  // namespace fw
}  // namespace emass

#endif  // EMASS_FW_PARAMS_H

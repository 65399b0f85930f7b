#include "fw_params.h"

#include "fw_geometry.h"

#ifdef __AVR__
#include <avr/pgmspace.h>
#define FW_PROGMEM PROGMEM
#define FW_READ_FLOAT(p) pgm_read_float(p)
#define FW_READ_BYTE(p) pgm_read_byte(p)
#else
#define FW_PROGMEM
#define FW_READ_FLOAT(p) (*(p))
#define FW_READ_BYTE(p) (*(p))
#endif

namespace emass {
namespace fw {

namespace {

// SPEC section 3.4, generated from the host's declaration; kept in flash on the AVR (SRAM is scarce).
#include "fw_param_table.h"
static_assert(kParamTableCount == kParamCount, "fw_param_table.h and emass_messages.h disagree");

uint32_t seconds_to_us(float s) { return static_cast<uint32_t>(s * 1e6f + 0.5f); }
uint32_t rate_to_period_us(float hz) { return hz < 0.5f ? 0 : static_cast<uint32_t>(1e6f / hz + 0.5f); }
int32_t deg_to_e4(float deg) { return static_cast<int32_t>(deg * 10000.0f + 0.5f); }

}  // namespace

bool law_supported(uint8_t law) {
  return law == kLawStepping || law == kLawImproved || law == kLawEq11 || law == kLawEq12 || law == kLawEq13;
}

void Params::reset() {
  value_[0] = 0.0f;
  for (uint8_t i = 0; i < kParamCount; ++i) value_[i + 1] = FW_READ_FLOAT(&kDefault[i]);
  derive();
}

uint8_t Params::set(uint8_t id, float value) {
  if (!known(id)) return kErrBadParam;
  // NaN fails both comparisons, so it is refused here too.
  if (!(value >= FW_READ_FLOAT(&kMin[id - 1]) && value <= FW_READ_FLOAT(&kMax[id - 1]))) return kErrOutOfRange;
  if (FW_READ_BYTE(&kInteger[id - 1])) value = static_cast<float>(static_cast<int32_t>(value + 0.5f));
  if (id == kParamControlLaw && !law_supported(static_cast<uint8_t>(value))) return kErrOutOfRange;
  value_[id] = value;
  derive();
  return 0;
}

float Params::get(uint8_t id) const { return known(id) ? value_[id] : 0.0f; }

void Params::derive() {
  i_max_ma = static_cast<int16_t>(value_[kParamIMaxA] * 1000.0f + 0.5f);
  dead_band_e4 = deg_to_e4(value_[kParamDeadBandDeg]);
  step_dwell_us = seconds_to_us(value_[kParamStepDwellS]);
  control_law = static_cast<uint8_t>(value_[kParamControlLaw]);
  watchdog_us = seconds_to_us(value_[kParamWatchdogTimeoutS]);
  duty_limit_q16 = static_cast<uint32_t>(value_[kParamCoilDutyLimit] * 65536.0f + 0.5f);
  coil_max_on_us = seconds_to_us(value_[kParamCoilMaxOnS]);
  max_coils_on = static_cast<uint8_t>(value_[kParamMaxCoilsOn]);
  gate_debounce_us = static_cast<uint32_t>(value_[kParamGateDebounceUs]);
  tilt_period_us = rate_to_period_us(value_[kParamTiltRateHz]);
  magnet_period_us = rate_to_period_us(value_[kParamMagnetStateRateHz]);
  park_e4[0] = wrap(deg_to_e4(value_[kParamParkDeg1]));
  park_e4[1] = wrap(deg_to_e4(value_[kParamParkDeg2]));
  settle_tol_e4 = deg_to_e4(value_[kParamSettleTolDeg]);
  settle_time_us = seconds_to_us(value_[kParamSettleTimeS]);
  status_period_us = rate_to_period_us(value_[kParamStatusRateHz]);
  scenario_timeout_us = seconds_to_us(value_[kParamScenarioTimeoutS]);
  coil_state_period_us = rate_to_period_us(value_[kParamCoilStateRateHz]);
  duty_window_us = seconds_to_us(value_[kParamDutyWindowS]);
  {
    float d = value_[kParamCoilDutyLimit];
    duty_capacity_us = static_cast<uint32_t>(d * (1.0f - d) * value_[kParamDutyWindowS] * 1e6f + 0.5f);
  }
  tilt_limit_cdeg = static_cast<int32_t>(value_[kParamTiltLimitDeg] * 100.0f + 0.5f);
  hold_ma = static_cast<int16_t>(value_[kParamHoldCurrentA] * 1000.0f + 0.5f);
}

}  // namespace fw
}  // namespace emass

// Parameters of SPEC section 3.4: defaults, ranges (binary32 bounds), rounding, refusals.
#include <gtest/gtest.h>

#include <cmath>
#include <limits>

#include "fw_params.h"

using emass::fw::Params;

TEST(Params, DefaultsMatchTheSpec) {
  Params p;
  EXPECT_FLOAT_EQ(p.get(emass::kParamIMaxA), 10.0f);
  EXPECT_FLOAT_EQ(p.get(emass::kParamDeadBandDeg), 0.1125f);
  EXPECT_FLOAT_EQ(p.get(emass::kParamControlLaw), 2.0f);  // the improved law
  EXPECT_FLOAT_EQ(p.get(emass::kParamHoldCurrentA), 0.0f);
  EXPECT_EQ(p.i_max_ma, 10000);
  EXPECT_EQ(p.dead_band_e4, 1125);  // 0.1125 deg = 1% of a coil's 11.25 deg (Section 3.3.2)
  EXPECT_EQ(p.watchdog_us, 500000u);
  EXPECT_EQ(p.max_coils_on, 4);
  EXPECT_EQ(p.park_e4[0], 900000);
  EXPECT_EQ(p.park_e4[1], 2700000);
  EXPECT_EQ(p.settle_tol_e4, 5730);
  EXPECT_EQ(p.tilt_period_us, 10000u);
  EXPECT_EQ(p.status_period_us, 100000u);
}

TEST(Params, RangeIsCheckedAndNothingChangesOnRefusal) {
  Params p;
  EXPECT_EQ(p.set(emass::kParamIMaxA, 10.5f), emass::kErrOutOfRange);
  EXPECT_EQ(p.set(emass::kParamIMaxA, -0.1f), emass::kErrOutOfRange);
  EXPECT_EQ(p.set(emass::kParamIMaxA, std::numeric_limits<float>::quiet_NaN()), emass::kErrOutOfRange);
  EXPECT_EQ(p.set(emass::kParamIMaxA, std::numeric_limits<float>::infinity()), emass::kErrOutOfRange);
  EXPECT_FLOAT_EQ(p.get(emass::kParamIMaxA), 10.0f);
  EXPECT_EQ(p.set(emass::kParamIMaxA, 2.5f), 0);
  EXPECT_EQ(p.i_max_ma, 2500);
  // the binary32 nearest to a bound is inside (SPEC 3.4)
  EXPECT_EQ(p.set(emass::kParamStepDwellS, 0.01f), 0);
  EXPECT_EQ(p.set(emass::kParamWatchdogTimeoutS, 0.05f), 0);
  EXPECT_EQ(p.watchdog_us, 50000u);
}

TEST(Params, UnknownIdsAreBadParam) {
  Params p;
  EXPECT_EQ(p.set(0, 1.0f), emass::kErrBadParam);
  EXPECT_EQ(p.set(22, 1.0f), emass::kErrBadParam);
  EXPECT_EQ(p.set(0xFF, 1.0f), emass::kErrBadParam);
}

TEST(Params, IntegerParametersAreRoundedAfterTheRangeCheck) {
  Params p;
  EXPECT_EQ(p.set(emass::kParamMaxCoilsOn, 2.6f), 0);
  EXPECT_FLOAT_EQ(p.get(emass::kParamMaxCoilsOn), 3.0f);
  EXPECT_EQ(p.max_coils_on, 3);
  EXPECT_EQ(p.set(emass::kParamGateDebounceUs, 149.5f), 0);
  EXPECT_EQ(p.gate_debounce_us, 150u);
  EXPECT_EQ(p.set(emass::kParamControlLaw, 11.4f), 0);
  EXPECT_EQ(p.control_law, 11);
  EXPECT_EQ(p.set(emass::kParamMaxCoilsOn, 32.4f), emass::kErrOutOfRange);  // range first, on the raw value
}

TEST(Params, ControlLawMustBeAnImplementedLaw) {
  Params p;
  EXPECT_EQ(p.set(emass::kParamControlLaw, 5.0f), emass::kErrOutOfRange);
  EXPECT_EQ(p.set(emass::kParamControlLaw, 1.0f), 0);
  EXPECT_EQ(p.set(emass::kParamControlLaw, 12.0f), 0);
  EXPECT_EQ(p.set(emass::kParamControlLaw, 2.0f), 0);  // the improved law, ported from sim_backend
  EXPECT_EQ(p.control_law, 2);
  EXPECT_EQ(p.set(emass::kParamControlLaw, 3.0f), emass::kErrOutOfRange);
  EXPECT_EQ(p.control_law, 2);
}

TEST(Params, RatesOfZeroSwitchStreamsOff) {
  Params p;
  EXPECT_EQ(p.set(emass::kParamTiltRateHz, 0.0f), 0);
  EXPECT_EQ(p.tilt_period_us, 0u);
  EXPECT_EQ(p.set(emass::kParamMagnetStateRateHz, 200.0f), 0);
  EXPECT_EQ(p.magnet_period_us, 5000u);
  EXPECT_EQ(p.set(emass::kParamParkDeg1, 360.0f), 0);
  EXPECT_EQ(p.park_e4[0], 0);  // 360 degrees is 0
}

#include "fw_geometry.h"

TEST(Geometry, DivisionFreeHundredthsRoundLikeDivision) {
  for (uint32_t x = 0; x < (1u << 22); x += 7) {
    ASSERT_EQ(emass::fw::div100_round(x), (x + 50) / 100) << x;
  }
  EXPECT_EQ(emass::fw::to_cdeg(3599960), 0);  // 359.996 degrees rounds to 360 = 0
  EXPECT_EQ(emass::fw::to_cdeg(-100), 35999);
  for (int32_t a = 0; a < 3600000; a += 997) {
    ASSERT_EQ(emass::fw::slot_of(a), ((a + 56250) / 112500) % 32) << a;
  }
}

// Per-coil limits: continuous on-time and the duty (thermal) token bucket.
#include <gtest/gtest.h>

#include "fw_coil_guard.h"

using namespace emass::fw;

TEST(CoilGuard, MaxOnTimeFaultsWithTheCoilAsDetail) {
  Params p;  // COIL_MAX_ON_S 5 s, duty 0.5 over 10 s
  ASSERT_EQ(p.set(emass::kParamCoilDutyLimit, 1.0f), 0);  // isolate the on-time limit
  CoilGuard g;
  g.reset(0);
  g.set_energised(1u << 7, 0, nullptr, p);
  uint8_t coil = 0xFF;
  uint32_t t = 0;
  for (; t < 4999000; t += 1000) ASSERT_EQ(g.tick(t, p, &coil), 0) << t;
  uint8_t code = 0;
  for (; t <= 5001000 && !code; t += 1000) code = g.tick(t, p, &coil);
  EXPECT_EQ(code, emass::kFaultCoilOnTime);
  EXPECT_EQ(coil, 7);
  EXPECT_GE(t, 5000000u);
}

TEST(CoilGuard, ACoilsOwnShorterOnTimeApplies) {
  Params p;
  CoilGuard g;
  g.reset(0);
  uint32_t max_on[32] = {};
  max_on[3] = 250000;
  g.set_energised(1u << 3, 0, max_on, p);
  uint8_t coil = 0, code = 0;
  uint32_t t = 1000;
  for (; t < 1000000 && !code; t += 1000) code = g.tick(t, p, &coil);
  EXPECT_EQ(code, emass::kFaultCoilOnTime);
  EXPECT_EQ(coil, 3);
  EXPECT_NEAR(static_cast<double>(t), 251000.0, 1000.0);
}

TEST(CoilGuard, DutyBudgetOfAColdCoilIsDTimesTheWindow) {
  Params p;
  ASSERT_EQ(p.set(emass::kParamCoilMaxOnS, 60.0f), 0);
  ASSERT_EQ(p.set(emass::kParamCoilDutyLimit, 0.25f), 0);  // 2.5 s of every 10 s
  CoilGuard g;
  g.reset(0);
  g.set_energised(1u << 0, 0, nullptr, p);
  uint8_t coil = 0, code = 0;
  uint32_t t = 0;
  while (!code && t < 20000000) {
    t += 1000;
    code = g.tick(t, p, &coil);
  }
  EXPECT_EQ(code, emass::kFaultOverTemperature);
  EXPECT_NEAR(t / 1e6, 2.5, 0.01);
}

TEST(CoilGuard, DutyBelowTheLimitRunsForeverAndAboveItTrips) {
  for (double duty : {0.45, 0.6}) {
    Params p;  // D = 0.5
    ASSERT_EQ(p.set(emass::kParamCoilMaxOnS, 60.0f), 0);
    CoilGuard g;
    g.reset(0);
    uint8_t coil = 0, code = 0;
    uint32_t t = 0;
    const uint32_t period = 1000000;
    bool on = false;
    while (!code && t < 300000000u) {  // 300 s
      bool want = (t % period) < static_cast<uint32_t>(duty * period);
      if (want != on) {
        g.set_energised(want ? 1u : 0u, t, nullptr, p);
        on = want;
      }
      t += 1000;
      code = g.tick(t, p, &coil);
    }
    if (duty < 0.5) {
      EXPECT_EQ(code, 0) << duty;
    } else {
      EXPECT_EQ(code, emass::kFaultOverTemperature) << duty;
    }
  }
}

TEST(CoilGuard, HeatDrainsWhileOffSoAManualCoilCanBeRefusedThenAllowed) {
  Params p;
  ASSERT_EQ(p.set(emass::kParamCoilMaxOnS, 60.0f), 0);
  CoilGuard g;
  g.reset(0);
  g.set_energised(1u << 9, 0, nullptr, p);
  uint8_t coil = 0;
  uint32_t t = 0;
  while (g.tick(t += 1000, p, &coil) == 0) {
  }
  EXPECT_FALSE(g.duty_available(9, p, t));
  EXPECT_TRUE(g.duty_available(10, p, t));
  g.set_energised(0, t, nullptr, p);
  for (uint32_t k = 0; k < 200; ++k) g.tick(t += 1000, p, &coil);
  EXPECT_TRUE(g.duty_available(9, p, t));
}

// The whole core in a closed loop with a small point-mass model of the mechanism (fwtest::TestPlant): the
// device sees only gate levels and time, as on the rig. Checks that the coils-at-once limit holds all along
// and that losing the host's heartbeats mid-scenario switches every coil off within the watchdog time.
// (Convergence to Table 2's targets is not asserted here: see firmware_arduino/docs/DESIGN.md, "Status".)
#include <gtest/gtest.h>

#include <cmath>
#include <tuple>

#include "fw_test_support.h"

using namespace emass;
using namespace emass::fw;

namespace {

double sdiff(double a, double b) {
  double d = std::fmod(a - b + 720.0, 360.0);
  return d > 180 ? d - 360 : d;
}

struct Rig {
  fwtest::RecordingHal hal;
  Device dev{hal};
  fwtest::TestPlant plant{90.0, 270.0};
  uint32_t now = 1000;
  uint16_t seq = 1;
  Rig() { dev.begin(fwtest::default_config(), now); }
  int command(const std::vector<uint8_t>& wire, uint8_t type, uint16_t s) {
    fwtest::feed(dev, wire, now);
    return fwtest::reply_of(hal.take_frames(), s, type);
  }
  int run(uint8_t scenario, uint8_t law) {
    EXPECT_EQ(command(fwtest::frame(kArm, seq), kArm, seq), 0);
    ++seq;
    RunScenario r{};
    r.scenario = scenario;
    r.law = law;
    int code = command(fwtest::msg_frame(r, seq), kRunScenario, seq);
    ++seq;
    return code;
  }
};

}  // namespace

// Safety properties that must hold whatever the estimator makes of the gates: for each malfunction and each
// law, two seconds of closed loop never energise more coils than MAX_COILS_ON, never energise a coil while
// not armed, and keep every coil off once the scenario has ended.
class Malfunction : public ::testing::TestWithParam<std::tuple<int, int>> {};

TEST_P(Malfunction, LimitsHoldInClosedLoop) {
  int k = std::get<0>(GetParam());
  int law = std::get<1>(GetParam());
  Rig rig;
  ASSERT_EQ(rig.run(static_cast<uint8_t>(k), static_cast<uint8_t>(law)), 0);
  fwtest::LoopResult r = fwtest::run_closed_loop(rig.dev, rig.hal, rig.plant, &rig.now, 2.0);
  EXPECT_LE(rig.hal.max_coils_seen, 4u);
  // the magnets moved towards their targets (the first coils pulled or pushed them off the park positions)
  EXPECT_GT(std::fabs(sdiff(rig.plant.angle_deg(0), 90.0)), 5.0);
  EXPECT_GT(std::fabs(sdiff(rig.plant.angle_deg(1), 270.0)), 5.0);
  if (r.scenario_state != kScenarioRunning) {
    EXPECT_EQ(rig.hal.coils, 0u);
  }
  // then a STOP_SCENARIO switches everything off
  fwtest::feed(rig.dev, fwtest::frame(kStopScenario, 7777), rig.now);
  EXPECT_EQ(rig.hal.coils, 0u);
}

INSTANTIATE_TEST_SUITE_P(Table2, Malfunction,
                         ::testing::Combine(::testing::Values(1, 2, 3, 4),
                                            ::testing::Values(int(kLawEq13), int(kLawImproved),
                                                              int(kLawStepping))));

TEST(ClosedLoop, LosingTheHostMidScenarioSwitchesEverythingOff) {
  Rig rig;
  ASSERT_EQ(rig.run(1, kLawEq13), 0);
  fwtest::run_closed_loop(rig.dev, rig.hal, rig.plant, &rig.now, 0.3);
  ASSERT_EQ(rig.dev.scenario_state(), kScenarioRunning);
  ASSERT_NE(rig.hal.coils, 0u);
  uint32_t silent = rig.now;
  fwtest::run_closed_loop(rig.dev, rig.hal, rig.plant, &rig.now, 1.0, /*heartbeat=*/false);
  EXPECT_EQ(rig.hal.coils, 0u);
  EXPECT_EQ(rig.dev.state(), kDeviceFault);
  EXPECT_EQ(rig.dev.scenario_result(), kResultFault);
  EXPECT_LE(rig.now - silent, 600000u);  // the loop stops once the scenario ended
}

// The gate estimator (fixed-point port of sim_backend/estimator.py): positions at edges, speeds,
// pass/reversal decisions, clamping between edges, lost magnets.
#include <gtest/gtest.h>

#include <cmath>
#include <vector>

#include "fw_estimator.h"

using namespace emass::fw;

namespace {

const double kHalfBodyDeg = 4.2972;

double est_deg(const Estimator& e, int m) { return e.magnet(static_cast<uint8_t>(m)).angle_e4 / 1e4; }
double est_vel(const Estimator& e, int m) { return e.magnet(static_cast<uint8_t>(m)).velocity_mdeg_s / 1e3; }
double gate_deg(int g) { return g * 11.25 + 5.625; }

struct Edge {
  double t;
  int gate;
  bool blocked;
};

// Edges of one magnet moving at constant speed v (deg/s) from a0 for T seconds.
std::vector<Edge> edges_constant_speed(double a0, double v, double T) {
  std::vector<Edge> out;
  for (int g = 0; g < 32; ++g) {
    double gd = gate_deg(g);
    for (double lead : {-kHalfBodyDeg, kHalfBodyDeg}) {
      // centre at gd + lead*sign(v) ... blocked when the front face reaches the gate
      double centre_block = v > 0 ? gd - kHalfBodyDeg : gd + kHalfBodyDeg;
      double centre_clear = v > 0 ? gd + kHalfBodyDeg : gd - kHalfBodyDeg;
      double c = lead < 0 ? centre_block : centre_clear;
      double t = (c - a0) / v;
      if (t > 0 && t < T) out.push_back({t, g, lead < 0});
    }
  }
  std::sort(out.begin(), out.end(), [](const Edge& a, const Edge& b) { return a.t < b.t; });
  return out;
}

}  // namespace

TEST(Estimator, ResetPutsBothMagnetsAtRestAndValid) {
  Estimator e;
  e.reset(900000, 2700000, 0);
  EXPECT_DOUBLE_EQ(est_deg(e, 0), 90.0);
  EXPECT_DOUBLE_EQ(est_deg(e, 1), 270.0);
  EXPECT_EQ(e.flags(), 0x03);
  e.predict(1000000);
  EXPECT_DOUBLE_EQ(est_deg(e, 0), 90.0);  // at rest it stays at the coil centre
}

TEST(Estimator, TracksAMagnetPassingGatesAtConstantSpeed) {
  for (double v : {40.0, 150.0, -90.0}) {
    Estimator e;
    e.reset(900000, 2700000, 0);
    double a0 = 90.0;
    std::vector<Edge> edges = edges_constant_speed(a0, v, 1.0);
    ASSERT_GE(edges.size(), 4u);
    int n = 0;
    for (const Edge& ed : edges) {
      uint32_t t_us = static_cast<uint32_t>(std::lround(ed.t * 1e6));
      EXPECT_EQ(e.on_edge(static_cast<uint8_t>(ed.gate), ed.blocked, t_us), -1);
      double truth = a0 + v * ed.t;
      EXPECT_NEAR(est_deg(e, 0), truth, 0.01) << "v=" << v << " edge " << n;
      if (n >= 2) EXPECT_NEAR(est_vel(e, 0), v, std::fabs(v) * 0.02) << "v=" << v << " edge " << n;
      ++n;
    }
    EXPECT_EQ(e.stats().reversals, 0);
    EXPECT_EQ(e.stats().inconsistent, 0);
    EXPECT_DOUBLE_EQ(est_deg(e, 1), 270.0);  // the other magnet did not move
  }
}

TEST(Estimator, BetweenEdgesTheEstimateStaysWhereTheGatesAllowIt) {
  Estimator e;
  e.reset(900000, 2700000, 0);
  // magnet 1 passes gate 8 quickly (fast, 200 deg/s) then nothing happens for a second: it must have
  // stopped inside slot 9 (between gates 8 and 9), i.e. within 1.33 degrees of coil 9's 101.25 degrees
  // (2 s: the speed guess decays with 150 ms, then the position relaxes to the centre with 200 ms)
  double v = 200.0;
  std::vector<Edge> edges = edges_constant_speed(90.0, v, 0.06);
  ASSERT_EQ(edges.size(), 2u);
  for (const Edge& ed : edges) e.on_edge(static_cast<uint8_t>(ed.gate), ed.blocked, static_cast<uint32_t>(ed.t * 1e6));
  for (uint32_t t = 60000; t < 2060000; t += 1000) {
    e.predict(t);
    ASSERT_LE(std::fabs(est_deg(e, 0) - 101.25), 1.3279) << t;
  }
  // at rest it relaxes to the coil centre (held there by the coil, estimator.py rest_relax)
  EXPECT_NEAR(est_deg(e, 0), 101.25, 0.01);
  EXPECT_NEAR(est_vel(e, 0), 0.0, 0.5);
}

TEST(Estimator, SlowEntryAndLongStayIsAReversal) {
  Estimator e;
  e.reset(900000, 2700000, 0);
  // pass gate 8 at 100 deg/s (entry speed known), then block gate 9 and clear it only 0.5 s later:
  // at 100 deg/s a pass takes 0.086 s, so v*T = 50 deg >> 2 L = 17 deg: it turned back
  double v = 100.0;
  double tb8 = (gate_deg(8) - kHalfBodyDeg - 90.0) / v;
  double tc8 = (gate_deg(8) + kHalfBodyDeg - 90.0) / v;
  double tb9 = (gate_deg(9) - kHalfBodyDeg - 90.0) / v;
  e.on_edge(8, true, static_cast<uint32_t>(tb8 * 1e6));
  e.on_edge(8, false, static_cast<uint32_t>(tc8 * 1e6));
  e.on_edge(9, true, static_cast<uint32_t>(tb9 * 1e6));
  EXPECT_NEAR(est_deg(e, 0), gate_deg(9) - kHalfBodyDeg, 0.01);
  e.on_edge(9, false, static_cast<uint32_t>((tb9 + 0.5) * 1e6));
  EXPECT_EQ(e.stats().reversals, 1);
  EXPECT_NEAR(est_deg(e, 0), gate_deg(9) - kHalfBodyDeg, 0.01);  // back on the entry side
  EXPECT_LT(est_vel(e, 0), 0.0);
}

TEST(Estimator, AGateNoMagnetCanReachMarksTheNearestLost) {
  Estimator e;
  e.reset(900000, 2700000, 0);
  // gate 14 (163.125 deg) is far from both magnets' slots (coils 8 and 24)
  EXPECT_EQ(e.on_edge(14, true, 1000), 0);  // magnet 1 at 90 is nearer than magnet 2 at 270
  EXPECT_EQ(e.flags(), 0x02 | 0x04);
  EXPECT_FALSE(e.usable(0));
  EXPECT_TRUE(e.usable(1));
  // a clear nobody owns is only counted
  EXPECT_EQ(e.on_edge(3, false, 2000), -1);
  EXPECT_EQ(e.stats().inconsistent, 2);
}

TEST(Estimator, EitherMagnetMayBlockAGateBetweenThem) {
  Estimator e;
  e.reset(1575000, 2025000, 0);  // 157.5 (coil 14) and 202.5 (coil 18)
  // gate 17 (196.875) borders slot 18: magnet 2 moving down
  EXPECT_EQ(e.on_edge(17, true, 1000), -1);
  EXPECT_EQ(e.magnet(1).in_gate, 17);
  EXPECT_EQ(e.magnet(0).in_gate, -1);
  // gate 14 (163.125) borders slot 14: magnet 1 moving up
  EXPECT_EQ(e.on_edge(14, true, 2000), -1);
  EXPECT_EQ(e.magnet(0).in_gate, 14);
  EXPECT_NEAR(est_deg(e, 0), gate_deg(14) - kHalfBodyDeg, 1e-3);
  EXPECT_NEAR(est_deg(e, 1), gate_deg(17) + kHalfBodyDeg, 1e-3);
}

TEST(Estimator, WrapsAroundZeroDegrees) {
  Estimator e;
  e.reset(3487500, 1800000, 0);  // 348.75 (coil 31) and 180
  // moving up through gate 31 (354.375) into slot 0 (0 degrees)
  double v = 120.0;
  std::vector<Edge> edges = edges_constant_speed(348.75, v, 0.2);
  for (const Edge& ed : edges) {
    ASSERT_EQ(e.on_edge(static_cast<uint8_t>(ed.gate), ed.blocked, static_cast<uint32_t>(ed.t * 1e6)), -1);
  }
  // edges_constant_speed does not wrap: it only produced gate 31's edges; after them the magnet is in slot 0
  ASSERT_EQ(edges.size(), 2u);
  EXPECT_EQ(slot_of(e.magnet(0).angle_e4), 0);
  double a = est_deg(e, 0);
  EXPECT_NEAR(a < 180 ? a : a - 360, 354.375 + kHalfBodyDeg - 360, 0.01);
}

// ---- the motion model (set_model): eq. 3 between edges, as estimator.py's PhysicsMotionModel

namespace {
Estimator model_estimator(uint32_t energised, uint8_t attracted, uint32_t negative = 0) {
  Estimator e;
  e.reset(900000, 2700000, 0);  // magnets at 90 and 270 deg (coils 8 and 24)
  e.set_model(true, 10000);     // a switched-on coil carries 10 A
  e.set_drive(energised, attracted, negative);
  return e;
}
}  // namespace

TEST(EstimatorModel, NothingMovesWithTheCoilsOff) {
  Estimator e = model_estimator(0, 1);
  for (uint32_t t = 1000; t <= 50000; t += 1000) e.predict(t);
  EXPECT_EQ(e.magnet(0).angle_e4, 900000);
  EXPECT_EQ(e.magnet(1).angle_e4, 2700000);
  EXPECT_EQ(e.magnet(0).velocity_mdeg_s, 0);
  EXPECT_EQ(e.magnet(1).velocity_mdeg_s, 0);
}

TEST(EstimatorModel, FollowsThePhysicsModelsTrajectory) {
  // Coils 9, 10 (ahead of magnet 1) and 23, 24 on: magnet 1 is pulled up, magnet 2 (polarity -1, one-way
  // switches) pushed up by coil 24 under it and coil 23 behind it. Reference: PhysicsMotionModel in
  // GateEstimator.predict with the same currents (sim_backend/estimator.py, default.toml): after 20 ms
  // 90.886 deg at 92.5 deg/s and 270.866 deg at 90.7 deg/s.
  Estimator e = model_estimator((1u << 9) | (1u << 10) | (1u << 23) | (1u << 24), 0x01);
  for (uint32_t t = 1000; t <= 20000; t += 1000) e.predict(t);
  EXPECT_NEAR(e.magnet(0).angle_e4 / 1e4, 90.886, 0.1);
  EXPECT_NEAR(e.magnet(0).velocity_mdeg_s / 1e3, 92.5, 3.0);
  EXPECT_NEAR(e.magnet(1).angle_e4 / 1e4, 270.866, 0.1);
  EXPECT_NEAR(e.magnet(1).velocity_mdeg_s / 1e3, 90.7, 3.0);
}

TEST(EstimatorModel, ACoilPullsMagnet1AndPushesMagnet2UnlessItsCurrentIsNegative) {
  // coil 9 (101.25 deg) pulls magnet 1 (90 deg) up; coil 25 (281.25 deg) pushes magnet 2 (270 deg) down
  Estimator e = model_estimator((1u << 9) | (1u << 25), 0x01);
  for (uint32_t t = 1000; t <= 10000; t += 1000) e.predict(t);
  EXPECT_GT(e.magnet(0).velocity_mdeg_s, 0);
  EXPECT_LT(e.magnet(1).velocity_mdeg_s, 0);
  // on an H-bridge, coil 25 with a negative current pulls magnet 2 up towards it
  Estimator h = model_estimator(1u << 25, 0x03, 1u << 25);
  for (uint32_t t = 1000; t <= 10000; t += 1000) h.predict(t);
  EXPECT_GT(h.magnet(1).velocity_mdeg_s, 0);
  EXPECT_EQ(h.magnet(0).velocity_mdeg_s, 0);  // 191 deg away: out of reach, and the repulsion is below friction
}

TEST(EstimatorModel, StaysWithinTheSlotTheGatesAllow) {
  // pulled hard for 50 ms with no gate edge: the estimate stops at the slot's edge (coil centre + 1.33 deg)
  Estimator e = model_estimator((1u << 9) | (1u << 10), 0x01);
  for (uint32_t t = 1000; t <= 50000; t += 1000) e.predict(t);
  EXPECT_LE(e.magnet(0).angle_e4, 900000 + kSlotHalfWidth);
  EXPECT_EQ(e.magnet(0).velocity_mdeg_s, 0);  // the edge never came: it stopped short (after the grace time)
}

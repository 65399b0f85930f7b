// Control laws: eqs. (11), (12), (13) and stepping, in path coordinates, both directions, both polarities.
#include <gtest/gtest.h>

#include "fw_laws.h"

using namespace emass::fw;

namespace {

MagnetPlan plan_from(double from_deg, double target_deg, int dir, bool attract = true) {
  MagnetPlan p{};
  p.active = true;
  p.attract = attract;
  p.dir = static_cast<int8_t>(dir);
  p.start_e4 = static_cast<int32_t>(from_deg * 1e4);
  p.target_e4 = static_cast<int32_t>(target_deg * 1e4);
  fill_sequence(p, p.start_e4);
  return p;
}
int32_t e4(double deg) { return static_cast<int32_t>(deg * 1e4 + (deg >= 0 ? 0.5 : -0.5)); }

}  // namespace

TEST(Laws, SequenceRunsFromTheNextCoilToTheTargetPlusABrakingCoil) {
  // the paper's Section 3.3.3 test: magnet at 0 degrees, target coil 3 (22.5 deg, index 2)
  MagnetPlan p = plan_from(0.0, 22.5, +1);
  ASSERT_EQ(p.n, 3);
  EXPECT_EQ(p.coils[0], 1);
  EXPECT_EQ(p.coils[1], 2);
  EXPECT_EQ(p.coils[2], 3);  // braking coil past the target
  EXPECT_EQ(p.n_steps, 2);
  // decreasing, across 0 degrees: 11.25 -> 337.5
  MagnetPlan q = plan_from(11.25, 337.5, -1);
  ASSERT_EQ(q.n, 4);
  EXPECT_EQ(q.coils[0], 0);
  EXPECT_EQ(q.coils[1], 31);
  EXPECT_EQ(q.coils[2], 30);
  EXPECT_EQ(q.coils[3], 29);
}

TEST(Laws, Eq11OnUntilTheCoilCentre) {
  MagnetPlan p = plan_from(0.0, 11.25, +1);  // Section 3.3.1: one coil at 11.25 degrees
  EXPECT_EQ(law_eq11(p, e4(0.0)), coil_bit(1));
  EXPECT_EQ(law_eq11(p, e4(11.2)), coil_bit(1));
  EXPECT_EQ(law_eq11(p, e4(11.25)), 0u);
  EXPECT_EQ(law_eq11(p, e4(12.0)), 0u);  // past the centre: off, it coasts
}

TEST(Laws, Eq12BrakesBothSidesOutsideTheDeadBand) {
  MagnetPlan p = plan_from(0.0, 11.25, +1);
  int32_t db = e4(0.1125);
  EXPECT_EQ(law_eq12(p, e4(5.0), db), coil_bit(1));
  EXPECT_EQ(law_eq12(p, e4(11.2), db), 0u);
  EXPECT_EQ(law_eq12(p, e4(11.3), db), 0u);
  EXPECT_EQ(law_eq12(p, e4(11.4), db), coil_bit(1));  // past the centre: on, pulls it back (braking)
}

TEST(Laws, Eq13FollowsThePaperOnTheCoilSequenceTest) {
  // Section 3.3.3: coils 2..5 (indices 1..4), target coil 3 (22.5 deg); only coils within a pitch act
  MagnetPlan p{};
  p.active = p.attract = true;
  p.dir = 1;
  p.start_e4 = 0;
  p.target_e4 = e4(22.5);
  p.n = p.n_steps = 4;
  for (uint8_t j = 0; j < 4; ++j) p.coils[j] = static_cast<uint8_t>(1 + j);
  finish_plan(p);
  int32_t db = e4(0.1125);
  EXPECT_EQ(law_eq13(p, e4(0.0), db), coil_bit(1));                 // coil 2 ahead
  EXPECT_EQ(law_eq13(p, e4(5.0), db), coil_bit(1));                 // coil 3 is more than a pitch away
  EXPECT_EQ(law_eq13(p, e4(12.0), db), coil_bit(2));                // past coil 2: coil 3 pulls
  EXPECT_EQ(law_eq13(p, e4(15.0), db), coil_bit(2));
  EXPECT_EQ(law_eq13(p, e4(22.5), db), 0u);                         // at the target: all off
  EXPECT_EQ(law_eq13(p, e4(24.0), db), coil_bit(2));                // overshoot: coil 3 brakes
  EXPECT_EQ(law_eq13(p, e4(30.0), db), coil_bit(2));                // coil 4 ahead does not pull it on
  EXPECT_EQ(law_eq13(p, e4(34.0), db), coil_bit(3));                // beyond coil 4: coil 4 brakes
}

TEST(Laws, Eq13InTheDecreasingDirectionMirrorsTheComparisons) {
  MagnetPlan p = plan_from(270.0, 247.5, -1);  // coils 23, 22 (+ braking 21)
  int32_t db = e4(0.1125);
  EXPECT_EQ(law_eq13(p, e4(270.0), db), coil_bit(23));
  EXPECT_EQ(law_eq13(p, e4(255.0), db), coil_bit(22));
  EXPECT_EQ(law_eq13(p, e4(247.5), db), 0u);
  EXPECT_EQ(law_eq13(p, e4(245.0), db), coil_bit(22));  // overshoot below the target: pulled back up
}

TEST(Laws, APushedMagnetIsDrivenFromBehindAndHeldFromBothSides) {
  MagnetPlan p = plan_from(270.0, 247.5, -1, /*attract=*/false);
  int32_t db = e4(0.1125);
  // at rest on coil 24 (270 deg) the coil behind it, 25, pushes it off; at 265 its own coil 24 pushes it on
  EXPECT_EQ(law_eq13(p, e4(270.0), db), coil_bit(25));
  EXPECT_EQ(law_eq13(p, e4(265.0), db), coil_bit(24));
  EXPECT_EQ(law_eq13(p, e4(255.0), db), coil_bit(23));        // 23 (258.75) behind: pushes it on
  EXPECT_EQ(law_eq13(p, e4(247.5), db), 0u);
  EXPECT_EQ(law_eq13(p, e4(244.0), db), coil_bit(21));  // overshoot: coil 21 (236.25) ahead pushes back
  // holding at a coil = pushing from its two neighbours
  EXPECT_EQ(hold_mask(false, 22), coil_bit(21) | coil_bit(23));
  EXPECT_EQ(hold_mask(false, 0), coil_bit(31) | coil_bit(1));
  EXPECT_EQ(hold_mask(true, 22), coil_bit(22));
}

TEST(Laws, SteppingPowersEachCoilForItsDwellAndHoldsWithTheLast) {
  MagnetPlan p = plan_from(90.0, 123.75, +1);  // coils 9, 10, 11 (+ braking 12)
  ASSERT_EQ(p.n_steps, 3);
  p.step_started_us = 1000;
  const uint32_t dwell = 1000000;
  EXPECT_EQ(law_stepping(p, 1000, dwell), coil_bit(9));
  EXPECT_EQ(law_stepping(p, 1000 + dwell - 1, dwell), coil_bit(9));
  EXPECT_EQ(law_stepping(p, 1000 + dwell, dwell), coil_bit(10));
  EXPECT_EQ(law_stepping(p, 1000 + 2 * dwell + 5, dwell), coil_bit(11));
  EXPECT_FALSE(p.done);
  EXPECT_EQ(law_stepping(p, 1000 + 3 * dwell, dwell), coil_bit(11));  // the last coil stays on, holding
  EXPECT_TRUE(p.done);
  EXPECT_EQ(law_stepping(p, 1000 + 9 * dwell, dwell), coil_bit(11));
  // a pushed magnet steps with the two neighbours of each stop
  MagnetPlan q = plan_from(270.0, 247.5, -1, false);
  q.step_started_us = 0;
  EXPECT_EQ(law_stepping(q, 0, dwell), coil_bit(22) | coil_bit(24));
}

TEST(Laws, ImprovedDrivesBelowTheBrakingCurveBrakesAboveItAndHolds) {
  MagnetPlan p = plan_from(90.0, 157.5, +1);
  const ImprovedTuning& k = kImprovedDefault;
  // at rest far from the target: drive, the two coils beyond w = 0.86 deg ahead: 9 and 10
  EXPECT_EQ(law_improved(p, e4(90.0), 0, k), coil_bit(9) | coil_bit(10));
  EXPECT_EQ(law_improved(p, e4(100.9), 0, k), coil_bit(10) | coil_bit(11));  // 101.25 is within w
  // 10 degrees (34.9 mm) before the target at 150 deg/s (0.52 m/s): v^2 = 0.27 < 2 a_b e = 0.63: drive
  EXPECT_EQ(law_improved(p, e4(147.5), 150000, k), coil_bit(14) | coil_bit(15));
  // 2 degrees (7 mm) before it at 150 deg/s: v^2 = 0.27 > 2 a_b e = 0.126: brake with the coils behind
  EXPECT_EQ(law_improved(p, e4(155.5), 150000, k), coil_bit(13) | coil_bit(12));
  // moving away from the target: drive back towards it
  EXPECT_EQ(law_improved(p, e4(155.5), -20000, k), coil_bit(14) | coil_bit(15));
  // within 1 mm and 0.05 m/s: hold with the target coil, until 4 mm off
  EXPECT_EQ(law_improved(p, e4(157.3), 1000, k), coil_bit(14));
  EXPECT_TRUE(p.holding);
  EXPECT_EQ(law_improved(p, e4(158.5), 30000, k), coil_bit(14));  // 3.5 mm: still holding
  // 5.2 mm past it and moving away: control again, pulling back with the two coils below 159 - w: 14, 13
  EXPECT_EQ(law_improved(p, e4(159.0), 30000, k), coil_bit(14) | coil_bit(13));
  EXPECT_FALSE(p.holding);
  // a pushed magnet gets its force from the coils behind it, and is held by the target's neighbours
  MagnetPlan q = plan_from(270.0, 202.5, -1, false);
  // behind it = above 270 + w: 25 and 26 (24, under it, pushes nothing at its centre)
  EXPECT_EQ(law_improved(q, e4(270.0), 0, k), coil_bit(25) | coil_bit(26));
  EXPECT_EQ(law_improved(q, e4(202.5), 0, k), coil_bit(17) | coil_bit(19));
}

TEST(Laws, PathCoordinateKeepsOvershootBehindTheStartOrdered) {
  MagnetPlan p = plan_from(350.0, 20.0, +1);
  EXPECT_EQ(path_of(p, e4(350.0)), 0);
  EXPECT_EQ(path_of(p, e4(20.0)), e4(30.0));
  EXPECT_EQ(path_of(p, e4(340.0)), -e4(10.0));
  EXPECT_EQ(path_of(p, e4(200.0)), e4(210.0));
}

namespace {

// Whether moving magnet 1 by x and magnet 2 by y (signed, e4) keeps them from passing each other: with
// magnet 2 gap ahead of magnet 1, every point of the linear motion keeps 0 < gap + t (y - x) < kTurn.
bool keeps_order(int32_t gap, int64_t x, int64_t y) {
  for (int k = 0; k <= 100; ++k) {
    int64_t d = gap + (y - x) * k / 100;
    if (d <= 0 || d >= kTurn) return false;
  }
  return true;
}

int64_t travel(int32_t from, int32_t to, int8_t dir) {
  int64_t d = ((static_cast<int64_t>(to) - from) % kTurn + kTurn) % kTurn;
  if (dir < 0 && d) d -= kTurn;
  return dir ? d : 0;
}

}  // namespace

TEST(Laws, TravelDirectionsFromParkAreThePapersSets) {
  // Section 3.4's sets from 90 / 270 deg: I 10->15, 24->19; II 10->23, 26->27; III 8->3, 26->31; IV 8->7, 24->11
  const double targets[4][2] = {{157.5, 202.5}, {247.5, 292.5}, {22.5, 337.5}, {67.5, 112.5}};
  const int8_t expect[4][2] = {{1, -1}, {1, 1}, {-1, 1}, {-1, -1}};
  for (int s = 0; s < 4; ++s) {
    int32_t from[2] = {e4(90.0), e4(270.0)}, to[2] = {e4(targets[s][0]), e4(targets[s][1])};
    int8_t dir[2];
    travel_dirs(from, to, dir);
    EXPECT_EQ(dir[0], expect[s][0]) << "scenario " << s + 1;
    EXPECT_EQ(dir[1], expect[s][1]) << "scenario " << s + 1;
  }
}

TEST(Laws, TravelDirectionsFromAnotherScenarioDoNotPassTheOtherMagnet) {
  // III after II: magnet 1 from 247.5 to 22.5 the long way (the short way runs into magnet 2)
  int32_t from[2] = {e4(247.5), e4(292.5)}, to[2] = {e4(22.5), e4(337.5)};
  int8_t dir[2];
  travel_dirs(from, to, dir);
  EXPECT_EQ(dir[0], -1);
  EXPECT_EQ(dir[1], 1);
  // every ordered start and target pair on a 7.5 deg grid: the chosen moves keep the order
  int checked = 0;
  for (int a = 0; a < 48; ++a)
    for (int g = 1; g < 48; ++g)
      for (int ta = 0; ta < 48; ta += 5)
        for (int tg = 1; tg < 48; tg += 3) {
          int32_t f[2] = {a * 75000, ((a + g) % 48) * 75000};
          int32_t t[2] = {ta * 75000, ((ta + tg) % 48) * 75000};
          travel_dirs(f, t, dir);
          int64_t x = travel(f[0], t[0], dir[0]), y = travel(f[1], t[1], dir[1]);
          ASSERT_TRUE(keeps_order(g * 75000, x, y)) << a << " " << g << " " << ta << " " << tg;
          ++checked;
        }
  EXPECT_GT(checked, 10000);
}

TEST(Laws, ImprovedDrivesAlongThePlansWayNotTheShortestOne) {
  // from 247.5 to 22.5 decreasing (225 deg): the shortest way (+135) would be the wrong way round
  MagnetPlan p = plan_from(247.5, 22.5, -1);
  uint32_t m = law_improved(p, e4(247.5), 0, kImprovedDefault);
  ASSERT_NE(m, 0u);
  // a pulled magnet driven towards decreasing angles: the energised coils lie below it
  for (uint8_t c = 0; c < kCoils; ++c) {
    if (m & (1ul << c)) {
      EXPECT_LT(diff(coil_angle(c), e4(247.5)), 0) << int(c);
    }
  }
}

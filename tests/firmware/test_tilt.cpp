// Integer atan2 / isqrt and the roll/pitch computation against the C library.
#include <gtest/gtest.h>

#include <cmath>

#include "fw_tilt.h"

using namespace emass::fw;

TEST(Tilt, Atan2IsWithinACentidegreeEverywhere) {
  double worst = 0;
  for (int i = 0; i < 3600; ++i) {
    double a = i * M_PI / 1800.0;
    for (double r : {40.0, 1000.0, 16384.0, 32767.0, 90000.0}) {
      int32_t y = static_cast<int32_t>(std::lround(r * std::sin(a)));
      int32_t x = static_cast<int32_t>(std::lround(r * std::cos(a)));
      double want = std::atan2(static_cast<double>(y), static_cast<double>(x)) * 18000.0 / M_PI;
      double got = atan2_cdeg(y, x);
      double err = std::fabs(want - got);
      if (err > 18000) err = 36000 - err;
      worst = std::max(worst, err);
    }
  }
  EXPECT_LE(worst, 1.0);  // centidegrees: the table's 0.2 and the rounding to a centidegree
  EXPECT_EQ(atan2_cdeg(0, 0), 0);
  EXPECT_EQ(atan2_cdeg(0, -5), 18000);
}

TEST(Tilt, IsqrtIsTheFloorOfTheSquareRoot) {
  for (uint32_t v : {0u, 1u, 2u, 3u, 4u, 99u, 100u, 65535u, 65536u, 1073741824u, 2147483647u, 4294967295u}) {
    uint32_t r = isqrt32(v);
    EXPECT_LE(static_cast<uint64_t>(r) * r, v);
    EXPECT_GT(static_cast<uint64_t>(r + 1) * (r + 1), v);
  }
}

TEST(Tilt, RollAndPitchFromGravityAndTare) {
  Tilt t;
  // 1 g = 16384 counts at +-2 g; tilted 10 degrees about x (roll) and -5 about y (pitch)
  double roll = 10 * M_PI / 180, pitch = -5 * M_PI / 180;
  double g = 16384;
  int16_t ax = static_cast<int16_t>(std::lround(-g * std::sin(pitch)));
  int16_t ay = static_cast<int16_t>(std::lround(g * std::cos(pitch) * std::sin(roll)));
  int16_t az = static_cast<int16_t>(std::lround(g * std::cos(pitch) * std::cos(roll)));
  t.feed(ax, ay, az, 1234);
  EXPECT_FALSE(t.work());  // one angle per call
  EXPECT_TRUE(t.work());
  EXPECT_TRUE(t.ready());
  EXPECT_NEAR(t.roll_cdeg(), 1000, 10);
  EXPECT_NEAR(t.pitch_cdeg(), -500, 10);
  EXPECT_EQ(t.time_us(), 1234u);
  t.tare();
  EXPECT_EQ(t.roll_cdeg(), 0);
  EXPECT_EQ(t.pitch_cdeg(), 0);
  t.feed(0, 0, 16384, 2000);
  t.work();
  t.work();
  EXPECT_NEAR(t.roll_cdeg(), -1000, 10);
  EXPECT_NEAR(t.pitch_cdeg(), 500, 10);
}

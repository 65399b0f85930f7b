// Gate debouncing: edges confirmed after GATE_DEBOUNCE_US, stamped with the start of the stable run.
#include <gtest/gtest.h>

#include "fw_gates.h"

using emass::fw::GateDebouncer;
using emass::fw::GateEdge;

TEST(Gates, EdgeIsConfirmedAfterTheDebounceWithItsFirstSampleTime) {
  GateDebouncer d;
  d.reset(0, 0);
  d.sample(1u << 5, 1000);
  GateEdge e[4];
  EXPECT_EQ(d.poll(1199, 200, e, 4), 0);  // not yet stable for 200 us
  ASSERT_EQ(d.poll(1200, 200, e, 4), 1);
  EXPECT_EQ(e[0].gate, 5);
  EXPECT_EQ(e[0].blocked, 1);
  EXPECT_EQ(e[0].time_us, 1000u);
  EXPECT_EQ(d.stable(), 1u << 5);
  d.sample(0, 5000);
  ASSERT_EQ(d.poll(6000, 200, e, 4), 1);
  EXPECT_EQ(e[0].blocked, 0);
  EXPECT_EQ(e[0].time_us, 5000u);
}

TEST(Gates, GlitchShorterThanTheDebounceIsIgnored) {
  GateDebouncer d;
  d.reset(0, 0);
  d.sample(1u << 31, 100);
  d.sample(0, 150);  // back before 200 us
  GateEdge e[4];
  EXPECT_EQ(d.poll(10000, 200, e, 4), 0);
  EXPECT_EQ(d.stable(), 0u);
}

TEST(Gates, BouncingEdgeIsStampedAtTheStartOfTheFinalStableRun) {
  GateDebouncer d;
  d.reset(0, 0);
  d.sample(1, 100);
  d.sample(0, 120);
  d.sample(1, 140);
  GateEdge e[2];
  EXPECT_EQ(d.poll(300, 200, e, 2), 0);
  ASSERT_EQ(d.poll(340, 200, e, 2), 1);
  EXPECT_EQ(e[0].time_us, 140u);
}

TEST(Gates, SimultaneousChangesLeaveInTimeOrderAndRespectTheCap) {
  GateDebouncer d;
  d.reset(0, 0);
  d.sample(1u << 7, 300);
  d.sample((1u << 7) | (1u << 2), 500);
  d.sample((1u << 7) | (1u << 2) | (1u << 20), 400 + 200);
  GateEdge e[1];
  ASSERT_EQ(d.poll(5000, 0, e, 1), 1);
  EXPECT_EQ(e[0].gate, 7);
  ASSERT_EQ(d.poll(5000, 0, e, 1), 1);
  EXPECT_EQ(e[0].gate, 2);
  ASSERT_EQ(d.poll(5000, 0, e, 1), 1);
  EXPECT_EQ(e[0].gate, 20);
  EXPECT_EQ(d.poll(5000, 0, e, 1), 0);
}

TEST(Gates, WorksAcrossTheMicrosecondWrap) {
  GateDebouncer d;
  d.reset(0, 0xFFFFFF00u);
  d.sample(1, 0xFFFFFFF0u);
  GateEdge e[1];
  EXPECT_EQ(d.poll(0x00000010u, 200, e, 1), 0);  // 32 us later
  ASSERT_EQ(d.poll(0x000000C0u, 200, e, 1), 1);  // 208 us later
  EXPECT_EQ(e[0].time_us, 0xFFFFFFF0u);
}

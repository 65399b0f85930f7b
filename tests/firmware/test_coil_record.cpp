// The coil record (SPEC 3.2.1) against what the firmware wrote to its outputs: closed loops of the four
// malfunctions with the improved law on the point-mass stand-in (fwtest::TestPlant), the transmit buffer
// drained at 115200 and at 9600 baud. Every output change must be in the record, at the microsecond it was
// written, or be counted as lost (and then only when the link cannot keep up).
#include <gtest/gtest.h>

#include <tuple>
#include <vector>

#include "emass_bytes.h"
#include "fw_test_support.h"

using namespace emass;
using namespace emass::fw;

namespace {

struct Written {
  uint32_t time_us;
  uint32_t energised;
};

struct Recorded {
  uint16_t index;
  uint32_t time_us;
  uint32_t energised;
  int16_t current_of_first;  // the set-point of the lowest energised coil
};

struct LoopRun {
  std::vector<Written> written;    // what the device wrote to its outputs (the changes), with poll times
  std::vector<Recorded> recorded;  // the transitions of every COIL_RECORD the host received
  std::vector<uint16_t> lost;      // COIL_RECORD.lost of each record
  std::vector<uint16_t> counters;
  uint16_t device_lost = 0;
  uint16_t device_changes = 0;
  uint16_t tx_dropped = 0;
  uint8_t scenario_state = 0;
  size_t max_payload = 0;
};

// Runs `scenario` with the improved law for up to `max_s`, the UART draining `baud / 10` bytes a second.
LoopRun run_scenario(uint8_t scenario, uint32_t baud, double max_s) {
  fwtest::RecordingHal hal(256);
  hal.auto_drain = false;
  Device dev(hal);
  fwtest::TestPlant plant(90.0, 270.0);
  uint32_t now = 1000;
  dev.begin(fwtest::default_config(), now);
  LoopRun out;
  auto collect = [&](const std::vector<fwtest::Frame>& frames) {
    for (const fwtest::Frame& f : frames) {
      if (f.type != kCoilRecord) continue;
      CoilRecordReader r;
      EXPECT_TRUE(r.begin(f.payload.data(), static_cast<uint8_t>(f.payload.size())));
      out.lost.push_back(r.lost);
      out.counters.push_back(r.counter);
      if (f.payload.size() > out.max_payload) out.max_payload = f.payload.size();
      CoilRecordTransition t;
      while (r.next(&t)) {
        int16_t first = 0;
        for (uint8_t c = 0; c < 32; ++c) {
          if (t.energised >> c & 1u) {
            first = t.current_of(c);
            break;
          }
        }
        out.recorded.push_back({t.index, t.time_us, t.energised, first});
      }
    }
  };
  fwtest::feed(dev, fwtest::frame(kArm, 1), now);
  RunScenario rs{};
  rs.scenario = scenario;
  rs.law = kLawImproved;
  std::vector<uint8_t> run_cmd = fwtest::msg_frame(rs, 2);  // fed by the loop: its changes are seen there
  size_t run_at = 0;
  collect(hal.take_frames());
  const uint32_t step_us = 20;
  const double bytes_per_us = baud / 10.0 * 1e-6;
  double drained = 0;
  uint32_t last_levels = plant.gates();
  uint32_t next_hb = now;
  uint16_t hb_seq = 40000;
  uint32_t start = now;
  uint32_t coils = hal.coils;
  bool ended = false;
  uint32_t end_us = 0;
  while ((now - start) < static_cast<uint32_t>(max_s * 1e6)) {
    plant.step(hal.coils, hal.coils_negative, dev.params().i_max_ma / 1000.0, step_us * 1e-6);
    now += step_us;
    uint32_t g = plant.gates();
    if (g != last_levels) {
      dev.on_gate_sample(g, now);
      last_levels = g;
    }
    if (static_cast<int32_t>(now - next_hb) >= 0) {
      HostHeartbeat h;
      h.host_time_ms = now / 1000;
      for (uint8_t b : fwtest::msg_frame(h, hb_seq++)) dev.on_byte(0, b, now);
      next_hb += 100000;
    }
    if ((now / step_us) % 5 == 0) {
      while (run_at < run_cmd.size() && dev.rx_ready(0)) {
        if (dev.on_byte(0, run_cmd[run_at++], now)) break;
      }
      dev.poll(now);
      if (hal.coils != coils) {
        out.written.push_back({now, hal.coils});
        coils = hal.coils;
      }
    }
    drained += step_us * bytes_per_us;
    uint16_t n = static_cast<uint16_t>(drained);
    drained -= n;
    hal.pending[0] = static_cast<uint16_t>(hal.pending[0] > n ? hal.pending[0] - n : 0);
    if ((now / step_us) % 500 == 0) collect(hal.take_frames());
    if (!ended && dev.scenario_state() != kScenarioRunning && dev.scenario_state() != kScenarioIdle) {
      ended = true;
      end_us = now;
    }
    // after the end, until the record has drained (at 9600 that takes a while)
    if (ended && now - end_us > 200000 && dev.record_changes_count() > 0 && hal.pending[0] == 0 &&
        now - end_us > 3000000) break;
  }
  collect(hal.take_frames());
  out.device_lost = dev.record_lost();
  out.device_changes = dev.record_changes_count();
  out.tx_dropped = dev.tx_dropped();
  out.scenario_state = dev.scenario_state();
  return out;
}

// The recorded transitions, consecutive equal masks merged (the record also holds set-point changes).
std::vector<Recorded> masks_only(const std::vector<Recorded>& r) {
  std::vector<Recorded> out;
  for (const Recorded& x : r) {
    if (out.empty() || out.back().energised != x.energised) out.push_back(x);
  }
  return out;
}

}  // namespace

class CoilRecord : public ::testing::TestWithParam<int> {};

TEST_P(CoilRecord, EveryOutputChangeIsRecordedAtItsInstantAt115200) {
  LoopRun r = run_scenario(static_cast<uint8_t>(GetParam()), 115200, 2.5);
  ASSERT_GT(r.written.size(), 20u) << "the law switched the coils";
  EXPECT_EQ(r.device_lost, 0);
  EXPECT_EQ(r.tx_dropped, 0);
  ASSERT_FALSE(r.recorded.empty());
  // consecutive indices from the first change after reset, in consecutive records
  for (size_t i = 0; i < r.recorded.size(); ++i) EXPECT_EQ(r.recorded[i].index, static_cast<uint16_t>(i)) << i;
  for (size_t i = 1; i < r.counters.size(); ++i) EXPECT_EQ(r.counters[i], static_cast<uint16_t>(r.counters[i - 1] + 1));
  EXPECT_EQ(r.recorded.size(), r.device_changes) << "every change reached the host";
  std::vector<Recorded> m = masks_only(r.recorded);
  ASSERT_EQ(m.size(), r.written.size());
  for (size_t i = 0; i < m.size(); ++i) {
    EXPECT_EQ(m[i].energised, r.written[i].energised) << i;
    EXPECT_EQ(m[i].time_us, r.written[i].time_us) << i;
    if (m[i].energised) {
      EXPECT_EQ(m[i].current_of_first, 10000) << i;  // I_MAX_A
    }
  }
  EXPECT_LE(r.max_payload, static_cast<size_t>(kMaxPayload));
}

TEST_P(CoilRecord, At9600TheRecordIsLosslessOrCountsWhatItLost) {
  LoopRun r = run_scenario(static_cast<uint8_t>(GetParam()), 9600, 2.5);
  ASSERT_GT(r.written.size(), 20u);
  ASSERT_FALSE(r.recorded.empty());
  // every recorded change is one the device made, at its instant; what is missing is counted
  std::vector<Recorded> m = masks_only(r.recorded);
  size_t j = 0;
  for (const Recorded& x : m) {
    while (j < r.written.size() && r.written[j].time_us < x.time_us) ++j;
    ASSERT_LT(j, r.written.size());
    EXPECT_EQ(x.time_us, r.written[j].time_us);
    EXPECT_EQ(x.energised, r.written[j].energised);
  }
  uint16_t gaps = 0;
  for (size_t i = 1; i < r.recorded.size(); ++i) {
    gaps = static_cast<uint16_t>(gaps + static_cast<uint16_t>(r.recorded[i].index - r.recorded[i - 1].index - 1));
  }
  EXPECT_EQ(gaps, r.device_lost) << "index gaps are the changes the device could not record";
  EXPECT_EQ(r.recorded.size() + r.device_lost, r.device_changes);
  EXPECT_EQ(r.lost.back(), r.device_lost);
  RecordProperty("lost", r.device_lost);
  RecordProperty("changes", r.device_changes);
}

INSTANTIATE_TEST_SUITE_P(Table2, CoilRecord, ::testing::Values(1, 2, 3, 4));

TEST(CoilRecordDevice, ASetPointChangeOfAnEnergisedCoilIsAChangeWithItsCurrent) {
  fwtest::RecordingHal hal;
  Device dev(hal);
  uint32_t now = 1000;
  dev.begin(fwtest::default_config(), now);
  fwtest::feed(dev, fwtest::frame(kArm, 1), now);
  SetCoil c{};
  c.coil = 3;
  c.current_ma = 2000;
  fwtest::feed(dev, fwtest::msg_frame(c, 2), now);
  c.current_ma = 3000;
  now += 5000;
  fwtest::feed(dev, fwtest::msg_frame(c, 3), now);
  c.current_ma = 0;
  now += 5000;
  fwtest::feed(dev, fwtest::msg_frame(c, 4), now);
  std::vector<fwtest::Frame> frames = hal.take_frames();
  for (int k = 0; k < 400; ++k) {
    dev.poll(now += 100);
    std::vector<fwtest::Frame> f = hal.take_frames();
    frames.insert(frames.end(), f.begin(), f.end());
  }
  std::vector<fwtest::Frame> rec = fwtest::of_type(frames, kCoilRecord);
  ASSERT_EQ(rec.size(), 1u);
  CoilRecordReader r;
  ASSERT_TRUE(r.begin(rec[0].payload.data(), static_cast<uint8_t>(rec[0].payload.size())));
  CoilRecordTransition t;
  std::vector<std::pair<uint32_t, int16_t>> got;
  while (r.next(&t)) got.push_back({t.time_us, t.current_of(3)});
  ASSERT_EQ(got.size(), 3u);
  EXPECT_EQ(got[0], std::make_pair(1000u, static_cast<int16_t>(2000)));
  EXPECT_EQ(got[1], std::make_pair(6000u, static_cast<int16_t>(3000)));
  EXPECT_EQ(got[2], std::make_pair(11000u, static_cast<int16_t>(0)));
  EXPECT_EQ(dev.record_lost(), 0);
}

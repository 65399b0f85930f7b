#include "fw_test_support.h"

#include <cmath>
#include <stdexcept>

#include "emass_bytes.h"

namespace fwtest {

using namespace emass;

void RecordingHal::write_coils(uint32_t energised, uint32_t negative) {
  coils = energised;
  coils_negative = negative;
  uint32_t n = popcount32(energised);
  if (n > max_coils_seen) max_coils_seen = n;
  coil_history.push_back(energised);
}

uint16_t RecordingHal::tx_free(uint8_t link) { return static_cast<uint16_t>(capacity - pending[link]); }

void RecordingHal::tx_write(uint8_t link, const uint8_t* data, uint8_t len) {
  if (len > tx_free(link)) throw std::runtime_error("tx_write beyond tx_free: the firmware would block");
  pending[link] = static_cast<uint16_t>(pending[link] + len);
  coils_at_write[link].push_back(coils);
  wire[link].insert(wire[link].end(), data, data + len);
}

std::vector<Frame> RecordingHal::take_frames(uint8_t link) {
  std::vector<Frame> out;
  size_t k = 0;
  for (uint8_t b : wire[link]) {
    if (host_rx[link].push(b)) {
      Frame f;
      f.coils_when_sent = k < coils_at_write[link].size() ? coils_at_write[link][k] : 0xFFFFFFFFu;
      ++k;
      f.type = host_rx[link].type();
      f.seq = host_rx[link].seq();
      f.payload.assign(host_rx[link].payload(), host_rx[link].payload() + host_rx[link].payload_len());
      out.push_back(f);
    }
  }
  wire[link].clear();
  coils_at_write[link].clear();
  if (auto_drain) pending[link] = 0;
  return out;
}

std::vector<uint8_t> frame(uint8_t type, uint16_t seq, const std::vector<uint8_t>& payload) {
  uint8_t out[kMaxWire];
  size_t n = encode_frame(type, seq, payload.empty() ? nullptr : payload.data(),
                          static_cast<uint8_t>(payload.size()), out, sizeof out);
  if (!n) throw std::runtime_error("frame does not encode");
  return std::vector<uint8_t>(out, out + n);
}

std::vector<uint8_t> from_hex(const std::string& hex) {
  std::vector<uint8_t> v;
  for (size_t i = 0; i + 1 < hex.size(); i += 2) v.push_back(static_cast<uint8_t>(std::stoi(hex.substr(i, 2), nullptr, 16)));
  return v;
}

void feed(fw::Device& d, const std::vector<uint8_t>& bytes, uint32_t now_us, uint8_t link) {
  for (uint8_t b : bytes) {
    if (d.on_byte(link, b, now_us)) {
      // a completed frame: the main loop would poll before reading more
      d.poll(now_us);
    }
  }
  for (int i = 0; i < 24; ++i) d.poll(now_us);  // let the replies' data go out
}

int reply_of(const std::vector<Frame>& frames, uint16_t seq, uint8_t type, int* count) {
  int result = -1;
  int n = 0;
  for (const Frame& f : frames) {
    if (f.type == kAck) {
      Ack a;
      if (a.decode(f.payload.data(), static_cast<uint8_t>(f.payload.size())) && a.acked_seq == seq &&
          a.acked_type == type) {
        if (result < 0) result = 0;
        ++n;
      }
    } else if (f.type == kNack) {
      Nack a;
      if (a.decode(f.payload.data(), static_cast<uint8_t>(f.payload.size())) && a.acked_seq == seq &&
          a.acked_type == type) {
        if (result < 0) result = a.error;
        ++n;
      }
    }
  }
  if (count) *count = n;
  return result;
}

std::vector<Frame> of_type(const std::vector<Frame>& frames, uint8_t type) {
  std::vector<Frame> out;
  for (const Frame& f : frames) {
    if (f.type == type) out.push_back(f);
  }
  return out;
}

fw::DeviceConfig default_config() {
  fw::DeviceConfig c{};
  c.capabilities = kCapHwWatchdog | kCapSerial1;
  c.board = kBoardMega2560;
  fw::parse_build_hash("0123456789abcdef", c.build_hash);
  c.reset_cause = kResetPowerOn;
  c.gate_levels = 0;
  return c;
}

// ---------------------------------------------------------------- plant

namespace {
const double kPi = 3.14159265358979323846;
const double kRadiusM = 0.2;
const double kPitchDeg = 11.25;
const double kHalfBodyDeg = 0.15 / 2 * 180 / kPi;  // 30 mm at 0.2 m
double wrap_deg(double a) {
  a = std::fmod(a, 360.0);
  return a < 0 ? a + 360.0 : a;
}
double sdiff(double a, double b) {
  double d = wrap_deg(a - b);
  return d > 180 ? d - 360 : d;
}
}  // namespace

TestPlant::TestPlant(double a1, double a2) : angle_{wrap_deg(a1), wrap_deg(a2)}, vel_{0, 0} {}

void TestPlant::step(uint32_t energised, uint32_t negative, double i_a, double dt_s) {
  const int pol[2] = {+1, -1};
  const double w = kPitchDeg / 2;
  for (int m = 0; m < 2; ++m) {
    double f = 0;
    for (int c = 0; c < 32; ++c) {
      if (!(energised & (1u << c))) continue;
      double i = (negative & (1u << c)) ? -i_a : i_a;
      double x = sdiff(angle_[m], c * kPitchDeg);
      if (std::fabs(x) > 3 * kPitchDeg) continue;
      f += -force_n_per_a * i * pol[m] * (x / w) * std::exp(0.5 - x * x / (2 * w * w));
    }
    // like-pole repulsion between the magnets, short range
    double d = sdiff(angle_[m], angle_[1 - m]) * kPi / 180 * kRadiusM;
    if (std::fabs(d) < 0.06) f += (d > 0 ? 1 : -1) * 0.5 * (0.06 - std::fabs(d)) / 0.06;
    double v = vel_[m] * kPi / 180 * kRadiusM;  // m/s
    double fc = mu * mass_kg * 9.81;
    double fd = -damping_n_s_m * v;
    if (std::fabs(v) < 1e-4 && std::fabs(f) <= fc) {
      vel_[m] = 0;  // sticking
      continue;
    }
    double fr = v != 0 ? -fc * (v > 0 ? 1 : -1) : -fc * (f > 0 ? 1 : -1);
    double a = (f + fr + fd) / mass_kg;
    double v_new = v + a * dt_s;
    if (v != 0 && (v_new > 0) != (v > 0) && std::fabs(f) <= fc) v_new = 0;  // friction stops it, no reversal
    vel_[m] = v_new / kRadiusM * 180 / kPi;
    angle_[m] = wrap_deg(angle_[m] + vel_[m] * dt_s);
  }
}

uint32_t TestPlant::gates() const {
  uint32_t g = 0;
  for (int k = 0; k < 32; ++k) {
    double ga = k * kPitchDeg + kPitchDeg / 2;
    for (int m = 0; m < 2; ++m) {
      if (std::fabs(sdiff(angle_[m], ga)) < kHalfBodyDeg) g |= 1u << k;
    }
  }
  return g;
}

LoopResult run_closed_loop(fw::Device& dev, RecordingHal& hal, TestPlant& plant, uint32_t* now_us, double max_s,
                           bool heartbeat) {
  LoopResult r;
  const uint32_t step_us = 20;  // the firmware's gate sampling period
  uint32_t start = *now_us;
  uint32_t last_levels = plant.gates();
  uint32_t next_hb = *now_us;
  uint16_t hb_seq = 40000;
  while ((*now_us - start) < static_cast<uint32_t>(max_s * 1e6)) {
    plant.step(hal.coils, hal.coils_negative, dev.params().i_max_ma / 1000.0, step_us * 1e-6);
    *now_us += step_us;
    uint32_t g = plant.gates();
    if (g != last_levels) {
      dev.on_gate_sample(g, *now_us);
      last_levels = g;
    }
    if (heartbeat && static_cast<int32_t>(*now_us - next_hb) >= 0) {
      HostHeartbeat h;
      h.host_time_ms = *now_us / 1000;
      for (uint8_t b : msg_frame(h, hb_seq++)) dev.on_byte(0, b, *now_us);
      next_hb += 100000;
    }
    if ((*now_us / step_us) % 5 == 0) dev.poll(*now_us);  // the main loop runs every ~100 us
    if ((*now_us / step_us) % 500 == 0) hal.take_frames();
    if (dev.scenario_state() != kScenarioRunning && dev.scenario_state() != kScenarioIdle) break;
  }
  r.time_s = (*now_us - start) * 1e-6;
  r.scenario_state = dev.scenario_state();
  r.scenario_result = dev.scenario_result();
  r.settled = r.scenario_state == kScenarioSettled;
  return r;
}

}  // namespace fwtest

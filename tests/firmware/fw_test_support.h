// Host test support for the firmware core: a recording Hal, frame capture through the real protocol decoder,
// frame builders, and a small point-mass model of the mechanism that turns coil outputs into gate levels.
// (Host test code only: STL allowed here.)
#ifndef EMASS_FW_TEST_SUPPORT_H
#define EMASS_FW_TEST_SUPPORT_H

#include <cstdint>
#include <string>
#include <vector>

#include "emass_frame.h"
#include "emass_messages.h"
#include "fw_device.h"

namespace fwtest {

struct Frame {
  uint8_t type;
  uint16_t seq;
  std::vector<uint8_t> payload;
  uint32_t coils_when_sent;  // coil outputs at the moment the firmware queued this frame
};

// Records coil writes and transmitted bytes; the transmit space per link is limited like a UART ring.
class RecordingHal : public emass::fw::Hal {
 public:
  explicit RecordingHal(uint16_t tx_capacity = 255) : capacity(tx_capacity) {}
  void write_coils(uint32_t energised, uint32_t negative) override;
  uint16_t tx_free(uint8_t link) override;
  void tx_write(uint8_t link, const uint8_t* data, uint8_t len) override;

  // Decodes (and removes) everything transmitted on `link` so far, as a host would.
  std::vector<Frame> take_frames(uint8_t link = 0);
  // Pretend the UART sent everything queued so far.
  void drain() {
    pending[0] = pending[1] = 0;
  }

  uint16_t capacity;
  uint16_t pending[2] = {0, 0};  // bytes queued and not yet "sent"
  bool auto_drain = true;        // take_frames() drains the ring
  std::vector<uint8_t> wire[2];
  uint32_t coils = 0;
  uint32_t coils_negative = 0;
  uint32_t max_coils_seen = 0;  // most coils energised at once
  std::vector<uint32_t> coil_history;
  std::vector<uint32_t> coils_at_write[2];  // one entry per tx_write (the firmware writes one frame per call)
  emass::FrameDecoder host_rx[2] = {emass::FrameDecoder(emass::kToHost), emass::FrameDecoder(emass::kToHost)};
};

// Wire bytes of a host->device frame.
std::vector<uint8_t> frame(uint8_t type, uint16_t seq, const std::vector<uint8_t>& payload = {});
template <class M>
std::vector<uint8_t> msg_frame(const M& m, uint16_t seq) {
  uint8_t p[emass::kMaxPayload];
  uint8_t n = m.encode(p, sizeof p);
  return frame(M::kType, seq, std::vector<uint8_t>(p, p + n));
}
std::vector<uint8_t> from_hex(const std::string& hex);

// Feeds bytes to the device on `link` (as many loop iterations as needed).
void feed(emass::fw::Device& d, const std::vector<uint8_t>& bytes, uint32_t now_us, uint8_t link = 0);

// Finds the reply (ACK or NACK) to (seq, type) among frames; returns -1 if none, else 0 for ACK or the
// NACK error code. `count` receives how many replies to that pair were found.
int reply_of(const std::vector<Frame>& frames, uint16_t seq, uint8_t type, int* count = nullptr);
std::vector<Frame> of_type(const std::vector<Frame>& frames, uint8_t type);

emass::fw::DeviceConfig default_config();

// A point-mass model of the two magnets in the tube, just enough to close the loop in the tests: each coil
// pulls a +1 magnet towards its centre with F = -k I x/w exp(1/2 - x^2 / (2 w^2)) (peak k I at x = w = half
// a pitch), a -1 magnet the other way; Coulomb friction with sticking, viscous damping. Not the project's
// physics model (sim_backend/physics): a stand-in with the right signs and orders of magnitude.
class TestPlant {
 public:
  TestPlant(double angle1_deg, double angle2_deg);
  // Advances dt_s with the given coil outputs (bit i = coil i at i_a amperes, negative bits reversed).
  void step(uint32_t energised, uint32_t negative, double i_a, double dt_s);
  // Gate levels as the sensors see them (bit g = gate g blocked).
  uint32_t gates() const;
  double angle_deg(int m) const { return angle_[m]; }
  double velocity_deg_s(int m) const { return vel_[m]; }

  // peak force per ampere: the physics model's f(z) peaks at 0.200 N/A, 20.5 mm from the coil centre
  // (sim_backend/physics/README.md), which the estimator's motion model carries (fw_force_tables.h)
  double force_n_per_a = 0.2;
  double mass_kg = 0.04;
  double mu = 0.05;
  double damping_n_s_m = 0.15;

 private:
  double angle_[2];
  double vel_[2];
};

// Runs the device against the plant: gate samples every sample_us, device poll every poll_us.
struct LoopResult {
  bool settled = false;
  double time_s = 0;
  uint8_t scenario_state = 0;
  uint8_t scenario_result = 0;
};
LoopResult run_closed_loop(emass::fw::Device& dev, RecordingHal& hal, TestPlant& plant, uint32_t* now_us,
                           double max_s, bool heartbeat = true);

}  // namespace fwtest

#endif

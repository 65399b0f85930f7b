// The simulated board (emass_sitl.h): the firmware core on a host, behind a C ABI.
//
// This file is to the host what arduino/board_mega.cpp + emass_fw.ino are to the Mega 2560: it implements
// the Hal (coil outputs, UART transmitters) and the MainLoop's board interface (bytes, gate samples, IMU,
// time) and runs the same MainLoop<> pass as the sketch. It holds no logic of the device.
#include "emass_sitl.h"

#include <math.h>
#include <new>
#include <string.h>

#include "fw_device.h"
#include "fw_hal.h"
#include "fw_loop.h"

namespace {

using emass::fw::Device;
using emass::fw::kLinks;

const uint32_t kGateSampleUs = 20;       // the Mega's 50 kHz gate sampling ISR (EMASS_GATE_SAMPLE_HZ)
const uint32_t kImuPeriodUs = 5000;      // TwiImu::kSamplePeriodUs
const uint16_t kTxRing = 256;            // uart::kTxSize
const uint32_t kRxFifo = 4096;           // bytes on their way into the receiver (wire + UART ring)
const uint32_t kTxOut = 16384;           // bytes sent and not yet taken by the caller
const uint32_t kTxChunks = 1024;
const uint32_t kGateFifo = 64;           // the gate ISR's sample ring
const uint32_t kCoilEvents = 512;

inline int32_t dt_us(uint32_t a, uint32_t b) { return static_cast<int32_t>(a - b); }

class SitlBoard : public emass::fw::Hal {
 public:
  explicit SitlBoard(const emass_sitl_config& cfg) : device_(*this) {
    memset(&rx_, 0, sizeof rx_);
    memset(&tx_, 0, sizeof tx_);
    now_ = cfg.start_us;
    now64_ = cfg.start_us;
    pass_us_ = cfg.pass_us ? cfg.pass_us : 1;
    for (uint8_t l = 0; l < kLinks; ++l) {
      // nanoseconds per byte at 8N1 (10 bit times)
      tx_[l].byte_ns = cfg.baud[l] ? static_cast<uint32_t>(10000000000ull / cfg.baud[l]) : 0;
    }
    gate_raw_ = cfg.gate_levels;
    gate_head_ = gate_count_ = 0;
    gate_last_t_ = cfg.start_us;
    gate_overflows_ = 0;
    coil_count_ = 0;
    energised_ = negative_ = 0;
    ax_ = ay_ = 0;
    az_ = 16384;
    imu_present_ = cfg.imu_present != 0;
    imu_started_ = false;
    imu_last_us_ = cfg.start_us;
    passes_ = 0;
    rx_overflows_ = 0;
    truth_set_ = false;
    emass::fw::DeviceConfig dc;
    memset(&dc, 0, sizeof dc);
    dc.capabilities = static_cast<uint16_t>(cfg.capabilities & ~emass::kCapImu);
    dc.board = cfg.board;
    memcpy(dc.build_hash, cfg.build_hash, 8);
    dc.reset_cause = cfg.reset_cause;
    dc.gate_levels = cfg.gate_levels;
    device_.force_ideal_sensing(cfg.force_ideal != 0);
    device_.begin(dc, now_);
  }

  // ---- Hal
  void write_coils(uint32_t energised, uint32_t negative) {
    energised_ = energised;
    negative_ = negative;
    if (coil_count_ < kCoilEvents) {
      coil_t_[coil_count_] = now_;
      coil_e_[coil_count_] = energised;
      coil_n_[coil_count_] = negative;
      ++coil_count_;
    } else {
      // the caller takes the events after every run, and run() stops before the record can fill
      coil_e_[kCoilEvents - 1] = energised;
      coil_n_[kCoilEvents - 1] = negative;
    }
  }

  uint16_t tx_free(uint8_t link) {
    Tx& t = tx_[link % kLinks];
    drain(t);
    return static_cast<uint16_t>(kTxRing - t.ring);
  }

  void tx_write(uint8_t link, const uint8_t* data, uint8_t len) {
    Tx& t = tx_[link % kLinks];
    drain(t);
    if (len > kTxRing - t.ring) len = static_cast<uint8_t>(kTxRing - t.ring);  // (Hal contract: never)
    if (t.byte_ns) {
      uint64_t now_ns = now64_ * 1000u;
      if (t.busy_until_ns < now_ns) t.busy_until_ns = now_ns;
      t.busy_until_ns += static_cast<uint64_t>(len) * t.byte_ns;
      t.ring = static_cast<uint16_t>(t.ring + len);
    }
    // the bytes, with the time they were handed to the transmitter
    if (t.out_len + len > kTxOut || t.n_chunks >= kTxChunks) {
      t.lost += len;
      return;
    }
    memcpy(t.out + t.out_len, data, len);
    t.out_len += len;
    if (t.n_chunks && t.chunk_t[t.n_chunks - 1] == now_ && t.chunk_len[t.n_chunks - 1] + len <= 0xFFFF) {
      t.chunk_len[t.n_chunks - 1] = static_cast<uint16_t>(t.chunk_len[t.n_chunks - 1] + len);
    } else {
      t.chunk_t[t.n_chunks] = now_;
      t.chunk_len[t.n_chunks] = len;
      ++t.n_chunks;
    }
  }

  // ---- MainLoop's board
  uint32_t now_us() { return now_; }

  int16_t read_byte(uint8_t link) {
    Rx& r = rx_[link % kLinks];
    if (!r.count) return -1;
    uint32_t i = r.head;
    if (dt_us(now_, r.t[i]) < 0) return -1;  // not arrived yet
    r.head = (r.head + 1) % kRxFifo;
    --r.count;
    return r.b[i];
  }

  bool gate_pop(uint32_t* blocked, uint32_t* t) {
    if (!gate_count_) return false;
    uint32_t i = gate_head_;
    if (dt_us(now_, gate_t_[i]) < 0) return false;  // not sampled yet
    *blocked = gate_b_[i];
    // as board_mega.cpp: the edge happened within the sampling period before the sample, its estimate is
    // the middle of that period
    *t = gate_t_[i] - kGateSampleUs / 2;
    gate_head_ = (gate_head_ + 1) % kGateFifo;
    --gate_count_;
    return true;
  }

  void imu_poll(uint32_t now, Device& device) {
    // TwiImu: the probe finds the IMU (or not) once, then one read every kImuPeriodUs
    if (!imu_started_) {
      imu_started_ = true;
      device.set_imu_present(imu_present_);
      imu_last_us_ = now - kImuPeriodUs;
    }
    if (!imu_present_ || dt_us(now, imu_last_us_) < static_cast<int32_t>(kImuPeriodUs)) return;
    imu_last_us_ = now;
    device.on_accel(ax_, ay_, az_, now);
  }

  void mark(uint8_t) {}

  // ---- inputs from the caller
  uint32_t rx(uint8_t link, const uint8_t* data, uint32_t len, uint32_t t_us, uint32_t dt_ns) {
    Rx& r = rx_[link % kLinks];
    uint32_t taken = 0;
    uint64_t off_ns = 0;
    for (; taken < len; ++taken, off_ns += dt_ns) {
      if (r.count >= kRxFifo) {
        rx_overflows_ += len - taken;
        break;
      }
      uint32_t tail = (r.head + r.count) % kRxFifo;
      r.b[tail] = data[taken];
      r.t[tail] = t_us + static_cast<uint32_t>(off_ns / 1000u);
      ++r.count;
    }
    return taken;
  }

  void gate(uint32_t t_us, uint8_t g, uint8_t blocked) {
    if (g >= emass::fw::kGates) return;
    // the ISR sees the change at its next sample
    uint32_t ts = t_us + (kGateSampleUs - t_us % kGateSampleUs) % kGateSampleUs;
    if (dt_us(ts, gate_last_t_) < 0) ts = gate_last_t_;  // (time order)
    uint32_t bit = 1ul << g;
    gate_raw_ = blocked ? (gate_raw_ | bit) : (gate_raw_ & ~bit);
    gate_last_t_ = ts;
    if (gate_count_) {
      uint32_t last = (gate_head_ + gate_count_ - 1) % kGateFifo;
      if (gate_t_[last] == ts) {  // the same sample saw both changes
        gate_b_[last] = gate_raw_;
        return;
      }
    }
    if (gate_count_ >= kGateFifo) {
      ++gate_overflows_;  // as on the Mega: the change is taken again with the next sample
      uint32_t last = (gate_head_ + gate_count_ - 1) % kGateFifo;
      gate_b_[last] = gate_raw_;
      return;
    }
    uint32_t tail = (gate_head_ + gate_count_) % kGateFifo;
    gate_t_[tail] = ts;
    gate_b_[tail] = gate_raw_;
    ++gate_count_;
  }

  void accel(int16_t ax, int16_t ay, int16_t az) {
    ax_ = ax;
    ay_ = ay;
    az_ = az;
  }

  void truth(const int32_t angle_e4[2], const int32_t velocity_mdeg_s[2]) {
    memcpy(truth_angle_, angle_e4, sizeof truth_angle_);
    memcpy(truth_velocity_, velocity_mdeg_s, sizeof truth_velocity_);
    truth_set_ = true;
  }

  uint32_t run(uint32_t until_us, uint32_t flags) {
    while (dt_us(until_us, now_) > 0) {
      if (truth_set_ && device_.ideal_run()) device_.set_truth(truth_angle_, truth_velocity_, now_);
      uint32_t chunks = tx_[0].n_chunks;
      loop_.pass(*this, device_);
      ++passes_;
      now_ += pass_us_;
      now64_ += pass_us_;
      if (coil_count_ >= kCoilEvents - 4) break;  // the caller must take the events first
      if ((flags & EMASS_SITL_STOP_ON_TX) && tx_[0].n_chunks != chunks) break;
    }
    return now_;
  }

  uint32_t take_tx(uint8_t link, uint8_t* out, uint32_t out_cap, uint32_t* chunk_t, uint16_t* chunk_len,
                   uint32_t chunk_cap) {
    Tx& t = tx_[link % kLinks];
    uint32_t n = 0, bytes = 0;
    while (n < t.n_chunks && n < chunk_cap && bytes + t.chunk_len[n] <= out_cap) {
      chunk_t[n] = t.chunk_t[n];
      chunk_len[n] = t.chunk_len[n];
      bytes += t.chunk_len[n];
      ++n;
    }
    memcpy(out, t.out, bytes);
    memmove(t.out, t.out + bytes, t.out_len - bytes);
    t.out_len -= bytes;
    memmove(t.chunk_t, t.chunk_t + n, (t.n_chunks - n) * sizeof t.chunk_t[0]);
    memmove(t.chunk_len, t.chunk_len + n, (t.n_chunks - n) * sizeof t.chunk_len[0]);
    t.n_chunks -= n;
    return n;
  }

  uint32_t tx_chunks(uint8_t link) const { return tx_[link % kLinks].n_chunks; }

  // the first pass at or after this time reads the accelerometer
  uint32_t next_accel_us() const { return imu_started_ ? imu_last_us_ + kImuPeriodUs : now_; }

  uint32_t take_coils(uint32_t* t, uint32_t* e, uint32_t* neg, uint32_t cap) {
    uint32_t n = coil_count_ < cap ? coil_count_ : cap;
    memcpy(t, coil_t_, n * sizeof *t);
    memcpy(e, coil_e_, n * sizeof *e);
    memcpy(neg, coil_n_, n * sizeof *neg);
    memmove(coil_t_, coil_t_ + n, (coil_count_ - n) * sizeof *t);
    memmove(coil_e_, coil_e_ + n, (coil_count_ - n) * sizeof *e);
    memmove(coil_n_, coil_n_ + n, (coil_count_ - n) * sizeof *neg);
    coil_count_ -= n;
    return n;
  }

  void status(emass_sitl_status* s) const {
    memset(s, 0, sizeof *s);
    const Device& d = device_;
    s->now_us = now_;
    s->state = d.state();
    s->scenario_state = d.scenario_state();
    s->scenario_result = d.scenario_result();
    s->scenario_law = d.scenario_law();
    s->faults = d.faults();
    s->tx_dropped = d.tx_dropped();
    s->energised = energised_;
    s->negative = negative_;
    for (uint8_t m = 0; m < emass::fw::kMagnets; ++m) {
      s->angle_e4[m] = d.estimator().magnet(m).angle_e4;
      s->velocity_mdeg_s[m] = d.estimator().magnet(m).velocity_mdeg_s;
    }
    s->estimate_flags = d.estimator().flags();
    s->ideal_run = d.ideal_run();
    s->last_fault_code = d.last_fault_code();
    s->last_fault_detail = d.last_fault_detail();
    s->passes = passes_;
    s->rx_overflows = rx_overflows_;
    s->gate_overflows = gate_overflows_;
  }

  const Device& device() const { return device_; }

 private:
  struct Rx {
    uint8_t b[kRxFifo];
    uint32_t t[kRxFifo];
    uint32_t head, count;
  };
  struct Tx {
    uint32_t byte_ns;        // 0: unlimited
    uint64_t busy_until_ns;  // the transmitter is busy with the ring's bytes until then
    uint16_t ring;           // bytes in the 256-byte transmit ring
    uint8_t out[kTxOut];
    uint32_t out_len;
    uint32_t chunk_t[kTxChunks];
    uint16_t chunk_len[kTxChunks];
    uint32_t n_chunks;
    uint32_t lost;
  };

  void drain(Tx& t) {
    if (!t.byte_ns || !t.ring) return;
    uint64_t now_ns = now64_ * 1000u;
    if (now_ns >= t.busy_until_ns) {
      t.ring = 0;
      return;
    }
    // bytes still waiting: those whose transmission ends after now
    uint64_t left = (t.busy_until_ns - now_ns + t.byte_ns - 1) / t.byte_ns;
    if (left < t.ring) t.ring = static_cast<uint16_t>(left);
  }

  Device device_;
  emass::fw::MainLoop<SitlBoard> loop_;
  uint32_t now_;    // device time (wraps at 2^32 us like the Mega's)
  uint64_t now64_;  // the same without the wrap, for the transmitters
  uint32_t pass_us_;
  Rx rx_[kLinks];
  Tx tx_[kLinks];
  uint32_t gate_raw_;
  uint32_t gate_t_[kGateFifo];
  uint32_t gate_b_[kGateFifo];
  uint32_t gate_head_, gate_count_;
  uint32_t gate_last_t_;
  uint32_t gate_overflows_;
  uint32_t coil_t_[kCoilEvents], coil_e_[kCoilEvents], coil_n_[kCoilEvents];
  uint32_t coil_count_;
  uint32_t energised_, negative_;
  int16_t ax_, ay_, az_;
  bool imu_present_, imu_started_;
  uint32_t imu_last_us_;
  uint32_t passes_;
  uint32_t rx_overflows_;
  bool truth_set_;
  int32_t truth_angle_[2];
  int32_t truth_velocity_[2];
};

inline SitlBoard* board(void* s) { return static_cast<SitlBoard*>(s); }
inline const SitlBoard* board(const void* s) { return static_cast<const SitlBoard*>(s); }

}  // namespace

extern "C" {

size_t emass_sitl_size(void) { return sizeof(SitlBoard); }
int emass_sitl_abi(void) { return EMASS_SITL_ABI; }

void emass_sitl_begin(void* mem, const emass_sitl_config* cfg) { new (mem) SitlBoard(*cfg); }

uint32_t emass_sitl_rx(void* s, uint8_t link, const uint8_t* data, uint32_t len, uint32_t t_us,
                       uint32_t dt_ns) {
  return board(s)->rx(link, data, len, t_us, dt_ns);
}

void emass_sitl_gate(void* s, uint32_t t_us, uint8_t gate, uint8_t blocked) { board(s)->gate(t_us, gate, blocked); }

void emass_sitl_accel(void* s, int16_t ax, int16_t ay, int16_t az) { board(s)->accel(ax, ay, az); }

void emass_sitl_truth(void* s, const int32_t angle_e4[2], const int32_t velocity_mdeg_s[2]) {
  board(s)->truth(angle_e4, velocity_mdeg_s);
}

uint32_t emass_sitl_run(void* s, uint32_t until_us, uint32_t flags) { return board(s)->run(until_us, flags); }

uint32_t emass_sitl_take_tx(void* s, uint8_t link, uint8_t* out, uint32_t out_cap, uint32_t* chunk_t_us,
                            uint16_t* chunk_len, uint32_t chunk_cap) {
  return board(s)->take_tx(link, out, out_cap, chunk_t_us, chunk_len, chunk_cap);
}

uint32_t emass_sitl_take_coils(void* s, uint32_t* t_us, uint32_t* energised, uint32_t* negative, uint32_t cap) {
  return board(s)->take_coils(t_us, energised, negative, cap);
}

uint32_t emass_sitl_tx_chunks(const void* s, uint8_t link) { return board(s)->tx_chunks(link); }

uint32_t emass_sitl_next_accel_us(const void* s) { return board(s)->next_accel_us(); }

void emass_sitl_get_status(const void* s, emass_sitl_status* out) { board(s)->status(out); }

float emass_sitl_param(const void* s, uint8_t id) {
  if (id < 1 || id > emass::kParamCount) return NAN;
  return board(s)->device().params().get(id);
}

}  // extern "C"

// Length: over 800 lines; the seams are command handling, the scenario runner and the streams with the
// coil record, with poll() over an enum of jobs: the split is not yet made.
#include "fw_device.h"

#include <string.h>

#include "emass_bytes.h"

namespace emass {
namespace fw {

namespace {

// Table 2 targets (centidegrees) and Section 3.4 coil sets (0-based first -> last, inclusive) per scenario
// 1..4 (malfunction of motor I..IV): {target1, target2}, {m1 first, m1 last, m2 first, m2 last}.
const uint16_t kTableTargets[4][2] = {{15750, 20250}, {24750, 29250}, {2250, 33750}, {6750, 11250}};
const uint8_t kTableCoils[4][4] = {{9, 14, 23, 18}, {9, 22, 25, 26}, {7, 2, 25, 30}, {7, 6, 23, 10}};

const uint8_t kNackBurst = 10;            // NACKs within kNackWindowUs: FAULT BAD_COMMAND (informational)
const uint32_t kNackWindowUs = 1000000;

bool latches(uint8_t code) {
  return code == kFaultWatchdog || code == kFaultOverTemperature || code == kFaultSupply ||
         code == kFaultMagnetLost || code == kFaultTiltLimit || code == kFaultCoilOnTime;
}

uint8_t hex_value(char c) {
  if (c >= '0' && c <= '9') return static_cast<uint8_t>(c - '0');
  if (c >= 'a' && c <= 'f') return static_cast<uint8_t>(c - 'a' + 10);
  if (c >= 'A' && c <= 'F') return static_cast<uint8_t>(c - 'A' + 10);
  return 0xFF;
}

int8_t sign_of(int32_t v) { return v < 0 ? -1 : 1; }

// mdeg/s -> decidegrees/s (MAGNET_STATE), |v| <= 600,000 mdeg/s by the estimator's clamp
int16_t ddeg_s(int32_t v_mdeg_s) {
  uint32_t a = static_cast<uint32_t>(v_mdeg_s < 0 ? -v_mdeg_s : v_mdeg_s);
  if (a > 3000000u) a = 3000000u;
  int32_t d = static_cast<int32_t>(div100_round(a));
  return static_cast<int16_t>(v_mdeg_s < 0 ? -d : d);
}

}  // namespace

void parse_build_hash(const char* hex, uint8_t out[8]) {
  memset(out, 0, 8);
  for (uint8_t i = 0; i < 16 && hex && hex[i]; ++i) {
    uint8_t v = hex_value(hex[i]);
    if (v == 0xFF) break;
    out[i / 2] = static_cast<uint8_t>(out[i / 2] | (i % 2 ? v : v << 4));
  }
}

Device::Device(Hal& hal) : hal_(hal), rx_{FrameDecoder(kToDevice), FrameDecoder(kToDevice)} {
  DeviceConfig c;
  memset(&c, 0, sizeof c);
  reset_state(c, 0);
}

void Device::begin(const DeviceConfig& config, uint32_t now) {
  reset_state(config, now);
  Fault f;
  f.device_time_us = now;
  f.code = kFaultReset;
  f.detail = config.reset_cause;
  send_msg(f);
}

void Device::reset_state(const DeviceConfig& config, uint32_t now) {
  // Coils first: nothing below may run with a coil on.
  energised_ = negative_ = 0;
  hal_.write_coils(0, 0);
  memset(current_ma_, 0, sizeof current_ma_);
  memset(max_on_us_, 0, sizeof max_on_us_);
  params_.reset();
  rx_[0].reset();
  rx_[1].reset();
  rx_pending_ = 0;
  edge_pending_ = false;
  drive_due_ = guard_due_ = false;
  est_.reset(params_.park_e4[0], params_.park_e4[1], now);
  // the estimator predicts with the motion model of the mechanism (fw_estimator.h): a switched-on coil
  // carries I_MAX_A
  est_.set_model(true, params_.i_max_ma);
  gates_.reset(config.gate_levels, now);
  guard_.reset(now);
  state_ = kDeviceIdle;
  faults_ = 0;
  caps_ = config.capabilities;
  board_ = config.board;
  memcpy(build_hash_, config.build_hash, 8);
  link_ = kLinkUsb;
  for (uint8_t l = 0; l < kLinks; ++l) tx_capacity_[l] = hal_.tx_free(l);
  last_rx_us_ = now;
  memset(replies_, 0, sizeof replies_);  // type 0 never matches a command
  reply_next_ = 0;
  post_ = kPostNone;
  post_params_ = 0;
  out_valid_ = false;
  out_type_ = out_len_ = 0;
  tx_seq_ = 0;
  tx_dropped_ = 0;
  nack_burst_ = 0;
  nack_window_us_ = now;
  coils_changed_us_ = now;
  coils_dirty_ = false;  // all off since .init3: the first COIL_STATE is the periodic one (or a change)
  rec_queued_ = 0;
  rec_head_ = rec_ready_ = 0;
  rec_open_ = false;
  rec_open_us_ = rec_last_us_ = now;
  rec_index_ = 0xFFFF;  // the first output change after reset is number 0
  rec_lost_ = rec_counter_ = 0;
  rec_framing_ = false;
  running_ = false;
  sc_id_ = sc_law_ = 0;
  sc_state_ = kScenarioIdle;
  sc_result_ = kResultNone;
  memset(plan_, 0, sizeof plan_);
  memset(req_, 0, sizeof req_);
  plans_pending_ = 0;
  ways_[0] = ways_[1] = 0;
  sc_start_us_ = sc_end_us_ = now;
  in_tol_ = false;
  in_tol_since_us_ = now;
  status_dirty_ = false;
  final_repeats_ = 0;
  last_tick_us_ = now;
  control_phase_ = 0;
  outputs_due_ = false;
  next_mask_ = next_negative_ = 0;
  last_hb_us_ = last_status_us_ = last_coil_us_ = last_magnet_us_ = last_tilt_us_ = now;
  gate_counter_ = tilt_counter_ = coil_counter_ = magnet_counter_ = 0;
  tilt_new_ = false;
  stream_rr_ = 0;
}

void Device::set_imu_present(bool present) {
  if (present) {
    caps_ = static_cast<uint16_t>(caps_ | kCapImu);
  } else {
    caps_ = static_cast<uint16_t>(caps_ & ~kCapImu);
  }
}

void Device::on_imu_failed(uint32_t now) {
  set_imu_present(false);
  raise_fault(kFaultImu, 0, now);
}

// ---------------------------------------------------------------- input

bool Device::on_byte(uint8_t link, uint8_t byte, uint32_t now) {
  if (link >= kLinks) return false;
  FrameDecoder& rx = rx_[link];
  const uint8_t pending = static_cast<uint8_t>(1u << link);
  if (rx_pending_ & pending) {
    // the caller did not wait for poll(): the frame must be executed before its buffer is overwritten
    rx_pending_ = static_cast<uint8_t>(rx_pending_ & ~pending);
    handle_frame(link, rx, rx_pending_us_[link]);
  }
  if (rx.push(byte)) {
    if (rx.type() == kHeartbeat) {
      handle_frame(link, rx, now);  // feeds the watchdog, nothing else
    } else {
      last_rx_us_ = now;  // the watchdog counts from the frame's arrival, not its execution
      rx_pending_ = static_cast<uint8_t>(rx_pending_ | pending);
      rx_pending_us_[link] = now;
    }
    return true;
  }
  const Rejection& r = rx.last_rejection();
  if ((r.reason == kRejectUnknownType || r.reason == kRejectBadLength) && r.type >= 0x01 && r.type <= 0x3F &&
      r.type != kHeartbeat) {
    // CRC-valid, so its type and seq can be trusted: tell the host why it was refused (SPEC 2.1, 4)
    link_ = link;
    uint8_t err = r.reason == kRejectUnknownType ? kErrUnknownType : kErrBadLength;
    send_reply(r.seq, r.type, err);
    note_nack(err, now);
    return true;
  }
  return r.reason != kRejectNone;
}

void Device::handle_frame(uint8_t link, const FrameDecoder& rx, uint32_t now) {
  last_rx_us_ = now;  // any valid host frame feeds the watchdog (SPEC section 4)
  link_ = link;
  uint8_t type = rx.type();
  if (type == kHeartbeat || type < 0x01 || type > 0x3F) return;
  uint16_t seq = rx.seq();
  if (type == kHello) {
    // HELLO starts a session (SPEC 4, 6): the previous session's commands are forgotten, so a new host
    // that counts its seq from 0 again is not answered with an old reply; HELLO itself changes nothing
    // that a second execution could repeat, so it is executed every time and not remembered
    memset(replies_, 0, sizeof replies_);
    reply_next_ = 0;
    post_params_ = 0;
    post_ = kPostNone;
    execute(type, rx.payload(), rx.payload_len(), now);
    send_reply(seq, type, 0);
    return;
  }
  for (uint8_t i = 0; i < 8; ++i) {
    if (replies_[i].type == type && replies_[i].seq == seq) {
      // a retransmission: not executed again, the remembered reply is sent again (SPEC section 4)
      send_reply(seq, type, replies_[i].error);
      return;
    }
  }
  post_ = kPostNone;
  uint8_t err = execute(type, rx.payload(), rx.payload_len(), now);
  replies_[reply_next_].seq = seq;
  replies_[reply_next_].type = type;
  replies_[reply_next_].error = err;
  reply_next_ = static_cast<uint8_t>((reply_next_ + 1) & 7);
  if (err) post_ = kPostNone;
  send_reply(seq, type, err);
  if (err) note_nack(err, now);
}

void Device::send_reply(uint16_t seq, uint8_t type, uint8_t error) {
  if (error == 0) {
    Ack a;
    a.acked_seq = seq;
    a.acked_type = type;
    queue_msg(a);
  } else {
    Nack n;
    n.acked_seq = seq;
    n.acked_type = type;
    n.error = error;
    queue_msg(n);
  }
}

void Device::note_nack(uint8_t error, uint32_t now) {
  if (dt_us(now, nack_window_us_) > static_cast<int32_t>(kNackWindowUs)) {
    nack_window_us_ = now;
    nack_burst_ = 0;
  }
  // detail: the error code of the NACK that completed the burst
  if (++nack_burst_ == kNackBurst) raise_fault(kFaultBadCommand, error, now);
}

uint8_t Device::execute(uint8_t type, const uint8_t* p, uint8_t len, uint32_t now) {
  switch (type) {
    case kHello:
      post_ = kPostHelloReply;
      return 0;
    case kArm:
      return cmd_arm(now);
    case kDisarm:
      all_coils_off(now);
      if (running_) end_scenario(kScenarioAborted, kResultAborted, now);
      state_ = faults_ ? static_cast<uint8_t>(kDeviceFault) : static_cast<uint8_t>(kDeviceIdle);
      return 0;
    case kEstop:
      all_coils_off(now);
      if (running_) end_scenario(kScenarioAborted, kResultAborted, now);
      state_ = kDeviceEstop;
      return 0;
    case kSetParam:
      return cmd_set_param(p, len);
    case kGetParam:
      return cmd_get_param(p, len);
    case kSetCoil:
      return cmd_set_coil(p, len, now);
    case kRunScenario:
      return cmd_run_scenario(p, len, now);
    case kStopScenario:
      if (running_) {
        all_coils_off(now);
        end_scenario(kScenarioAborted, kResultAborted, now);
      }
      return 0;
    case kTareTilt:
      if (!(caps_ & kCapImu) || !tilt_.ready()) return kErrNoImu;
      tilt_.tare();
      return 0;
    case kStepMagnet:
      return cmd_step_magnet(p, len, now);
    case kSetEstimate:
      return cmd_set_estimate(p, len, now);
    case kClearFaults:
      all_coils_off(now);
      if (running_) end_scenario(kScenarioAborted, kResultAborted, now);
      faults_ = 0;
      if (state_ != kDeviceEstop) state_ = kDeviceIdle;
      return 0;
    default:
      return kErrUnknownType;
  }
}

uint8_t Device::cmd_arm(uint32_t now) {
  if (state_ == kDeviceEstop) return kErrBadState;
  if (faults_ || state_ == kDeviceFault) return kErrFaultActive;
  if (state_ == kDeviceIdle) {
    state_ = kDeviceArmed;
    last_rx_us_ = now;
  }
  return 0;
}

uint8_t Device::cmd_set_param(const uint8_t* p, uint8_t len) {
  SetParam m;
  if (!m.decode(p, len)) return kErrBadLength;
  if (running_) return kErrBadState;
  uint8_t err = params_.set(m.param, m.value);
  if (err) return err;
  if (m.param == kParamIMaxA) est_.set_model(true, params_.i_max_ma);
  post_ = kPostParam;
  post_params_ = bit32(m.param);
  return 0;
}

uint8_t Device::cmd_get_param(const uint8_t* p, uint8_t len) {
  GetParam m;
  if (!m.decode(p, len)) return kErrBadLength;
  if (m.param == kParamAll) {
    post_params_ = 0;
    for (uint8_t id = 1; id <= kParamCount; ++id) post_params_ |= bit32(id);
  } else {
    if (!Params::known(m.param)) return kErrBadParam;
    post_params_ = bit32(m.param);
  }
  post_ = kPostParam;
  return 0;
}

uint8_t Device::cmd_set_coil(const uint8_t* p, uint8_t len, uint32_t now) {
  SetCoil m;
  if (!m.decode(p, len)) return kErrBadLength;
  if (m.coil >= kCoils) return kErrOutOfRange;
  if (m.current_ma < 0 && !(caps_ & kCapBidirectional)) return kErrOutOfRange;
  int32_t mag = m.current_ma < 0 ? -static_cast<int32_t>(m.current_ma) : m.current_ma;
  if (mag > params_.i_max_ma) return kErrOutOfRange;
  if (static_cast<uint32_t>(m.max_on_ms) * 1000u > params_.coil_max_on_us) return kErrOutOfRange;
  if (state_ == kDeviceIdle) return kErrNotArmed;
  if (state_ == kDeviceFault) return kErrFaultActive;
  if (state_ != kDeviceArmed) return kErrBadState;  // RUNNING (the scenario owns the coils) or ESTOP
  uint32_t bit = coil_bit(m.coil);
  uint32_t mask = energised_;
  uint32_t neg = negative_;
  if (mag == 0) {
    mask &= ~bit;
    neg &= ~bit;
  } else {
    if (!(mask & bit) && popcount32(mask) >= params_.max_coils_on) return kErrLimit;
    if (!guard_.duty_available(m.coil, params_, now)) return kErrLimit;
    if (energised_ & bit) {
      // a new set-point restarts the coil's own on-time limit
      guard_.set_energised(energised_ & ~bit, now, max_on_us_, params_);
      energised_ &= ~bit;
    }
    mask |= bit;
    neg = m.current_ma < 0 ? (neg | bit) : (neg & ~bit);
  }
  max_on_us_[m.coil] = static_cast<uint32_t>(m.max_on_ms) * 1000u;
  current_ma_[m.coil] = static_cast<int16_t>(mag);
  set_outputs(mask, neg, now);
  return 0;
}

uint8_t Device::cmd_run_scenario(const uint8_t* p, uint8_t len, uint32_t now) {
  RunScenario m;
  if (!m.decode(p, len)) return kErrBadLength;
  uint8_t law = m.law == kLawDefault ? params_.control_law : m.law;
  if (!law_supported(law)) return kErrBadLaw;
  if (m.scenario > kScenarioNeutral) return kErrOutOfRange;
  int32_t target[2];
  const uint8_t* c1 = 0;
  const uint8_t* c2 = 0;
  uint8_t n1 = 0, n2 = 0;
  if (m.scenario == kScenarioCustom) {
    if (m.target1_cdeg >= 36000 || m.target2_cdeg >= 36000) return kErrOutOfRange;
    for (uint8_t i = 0; i < m.n1 + m.n2; ++i) {
      if (m.coils[i] >= kCoils) return kErrOutOfRange;
    }
    target[0] = from_cdeg(m.target1_cdeg);
    target[1] = from_cdeg(m.target2_cdeg);
    c1 = m.coils1();
    c2 = m.coils2();
    n1 = m.n1;
    n2 = m.n2;
  } else if (m.scenario == kScenarioNeutral) {
    target[0] = params_.park_e4[0];
    target[1] = params_.park_e4[1];
  } else {
    target[0] = from_cdeg(kTableTargets[m.scenario - 1][0]);
    target[1] = from_cdeg(kTableTargets[m.scenario - 1][1]);
  }
  bool ideal = (m.flags & kRunIdealSensing) || force_ideal_;
  if ((m.flags & kRunIdealSensing) && !(caps_ & kCapSimulated)) return kErrOutOfRange;  // no true positions
  if (state_ != kDeviceArmed || running_) return kErrBadState;
  if (!ideal && (!est_.usable(0) || !est_.usable(1))) return kErrBadState;  // SET_ESTIMATE first
  ideal_ = ideal;
  bool active[2] = {true, true};
  uint8_t err = start_scenario(m.scenario, law, target, c1, n1, c2, n2, active, now);
  if (err) return err;
  if (m.scenario >= kScenarioMotor1 && m.scenario <= kScenarioMotor4) {
    // the paper's coil sets replace the filled-in ones (plus the braking coil past the target)
    const uint8_t* s = kTableCoils[m.scenario - 1];
    for (uint8_t mg = 0; mg < kMagnets; ++mg) {
      req_[mg].table = true;
      req_[mg].first = s[2 * mg];
      req_[mg].last = s[2 * mg + 1];
    }
  }
  return 0;
}

uint8_t Device::cmd_step_magnet(const uint8_t* p, uint8_t len, uint32_t now) {
  StepMagnet m;
  if (!m.decode(p, len)) return kErrBadLength;
  if (m.magnet > 1) return kErrOutOfRange;
  if (m.steps < -31 || m.steps > 31) return kErrOutOfRange;
  if (state_ != kDeviceArmed || running_) return kErrBadState;
  if (!est_.usable(m.magnet)) return kErrBadState;
  if (m.steps == 0) return 0;
  {
    // onto or past the other magnet is refused (magnets cannot pass each other)
    uint8_t here = slot_of(est_.magnet(m.magnet).angle_e4);
    uint8_t other = slot_of(est_.magnet(static_cast<uint8_t>(1 - m.magnet)).angle_e4);
    int8_t step = m.steps > 0 ? 1 : -1;
    uint8_t c = here;
    for (int8_t k = 0; k < (m.steps > 0 ? m.steps : -m.steps); ++k) {
      c = static_cast<uint8_t>((c + kCoils + step) & (kCoils - 1));
      if (c == other) return kErrOutOfRange;
    }
  }
  int32_t target[2];
  bool active[2] = {false, false};
  active[m.magnet] = true;
  for (uint8_t i = 0; i < kMagnets; ++i) target[i] = coil_angle(slot_of(est_.magnet(i).angle_e4));
  target[m.magnet] = wrap(target[m.magnet] + static_cast<int32_t>(m.steps) * kPitch);
  uint8_t seq[32];
  uint8_t n = 0;
  uint8_t c = slot_of(est_.magnet(m.magnet).angle_e4);
  int8_t dir = m.steps > 0 ? 1 : -1;
  for (int8_t k = 0; k < (m.steps > 0 ? m.steps : -m.steps); ++k) {
    c = static_cast<uint8_t>((c + kCoils + dir) % kCoils);
    seq[n++] = c;
  }
  const uint8_t* c1 = m.magnet == 0 ? seq : 0;
  const uint8_t* c2 = m.magnet == 1 ? seq : 0;
  return start_scenario(kScenarioCustom, kLawStepping, target, c1, m.magnet == 0 ? n : 0, c2,
                        m.magnet == 1 ? n : 0, active, now);
}

uint8_t Device::cmd_set_estimate(const uint8_t* p, uint8_t len, uint32_t now) {
  SetEstimate m;
  if (!m.decode(p, len)) return kErrBadLength;
  if (m.angle1_cdeg >= 36000 || m.angle2_cdeg >= 36000) return kErrOutOfRange;
  if (running_) return kErrBadState;
  est_.reset(from_cdeg(m.angle1_cdeg), from_cdeg(m.angle2_cdeg), now);
  return 0;
}

// ---------------------------------------------------------------- scenarios

void Device::plan_ways() {
  // the way round for each magnet that does not run into the other (on its way to its own target)
  int32_t froms[2], tos[2];
  for (uint8_t mg = 0; mg < kMagnets; ++mg) {
    froms[mg] = est_.magnet(mg).angle_e4;
    tos[mg] = req_[mg].active ? wrap(req_[mg].target_e4) : froms[mg];
  }
  travel_dirs(froms, tos, ways_);
}

void Device::plan_magnet(uint8_t mg, uint32_t now) {
  const PlanRequest& rq = req_[mg];
  MagnetPlan& pl = plan_[mg];
  memset(&pl, 0, sizeof pl);
  pl.active = rq.active;
  // magnet 1 is attracted by a positive current; magnet 2 only on an H-bridge (with a negative current)
  pl.attract = kPolarity[mg] > 0 || (caps_ & kCapBidirectional);
  int32_t from = est_.magnet(mg).angle_e4;
  pl.start_e4 = from;
  pl.target_e4 = wrap(rq.target_e4);
  int8_t way = ways_[mg] ? ways_[mg] : 1;  // plan_ways()
  if (rq.table && way == (rq.last >= rq.first ? 1 : -1)) {
    pl.dir = way;
    for (uint8_t c = rq.first;; c = static_cast<uint8_t>(c + pl.dir)) {
      pl.coils[pl.n++] = c;
      if (c == rq.last) break;
    }
    pl.n_steps = pl.n;
    pl.coils[pl.n++] = static_cast<uint8_t>((rq.last + kCoils + pl.dir) & (kCoils - 1));
    finish_plan(pl);
  } else {
    // a table set that goes the other way (the magnets did not start where the paper's sets do) is
    // replaced by every coil on the way
    if (rq.n >= 2 && !rq.table) {
      pl.dir = sign_of(diff(coil_angle(rq.coils[1]), coil_angle(rq.coils[0])));
    } else if (rq.n == 1 && !rq.table) {
      pl.dir = sign_of(diff(coil_angle(rq.coils[0]), from));
    } else {
      pl.dir = way;
    }
    if (rq.n == 0 || rq.table) {
      fill_sequence(pl, from);
    } else {
      for (uint8_t j = 0; j < rq.n; ++j) pl.coils[j] = rq.coils[j];
      pl.n = rq.n;
      pl.n_steps = pl.n;
      finish_plan(pl);
    }
  }
  pl.step_index = 0;
  pl.step_started_us = now;
  pl.done = false;
  // 100 * 2^16 / (total / 64): progress_pct() multiplies (done / 64) by it; 0 = no travel
  int32_t total = path_of(pl, pl.target_e4) >> 6;
  pct_total64_[mg] = total;
  pct_recip_[mg] = total > 0 ? static_cast<uint32_t>(6553600u / static_cast<uint32_t>(total)) : 0;
}

uint8_t Device::start_scenario(uint8_t scenario, uint8_t law, const int32_t target_e4[2], const uint8_t* coils1,
                               uint8_t n1, const uint8_t* coils2, uint8_t n2, const bool active[2],
                               uint32_t now) {
  final_repeats_ = 0;  // the previous run's end is not repeated into this one
  all_coils_off(now);  // manual coils never carry over into a scenario
  const uint8_t* coils[2] = {coils1, coils2};
  const uint8_t n[2] = {n1, n2};
  for (uint8_t mg = 0; mg < kMagnets; ++mg) {
    PlanRequest& rq = req_[mg];
    rq.target_e4 = target_e4[mg];
    rq.active = active[mg];
    rq.table = false;
    rq.n = coils[mg] ? (n[mg] < kMaxSequence ? n[mg] : kMaxSequence) : 0;
    for (uint8_t j = 0; j < rq.n; ++j) rq.coils[j] = coils[mg][j];
    plan_[mg].active = false;  // no law runs until its plan is made (poll)
  }
  plans_pending_ = 7;
  running_ = true;
  sc_id_ = scenario;
  sc_law_ = law;
  sc_state_ = kScenarioRunning;
  sc_result_ = kResultNone;
  sc_start_us_ = now;
  in_tol_ = false;
  state_ = kDeviceRunning;
  last_tick_us_ = now - kTickUs;  // first control tick at the next poll
  post_ = kPostScenarioStatus;
  last_status_us_ = now;
  return 0;
}

void Device::run_law(uint8_t i, uint32_t now) {
  MagnetPlan& pl = plan_[i];
  want_[i] = 0;
  if (!pl.active) return;
  int32_t phi = est_.magnet(i).angle_e4;
  switch (sc_law_) {
    case kLawEq11:
      want_[i] = law_eq11(pl, phi);
      break;
    case kLawEq12:
      want_[i] = law_eq12(pl, phi, params_.dead_band_e4);
      break;
    case kLawStepping:
      want_[i] = law_stepping(pl, now, params_.step_dwell_us);
      break;
    case kLawImproved:
      want_[i] = law_improved(pl, phi, est_.magnet(i).velocity_mdeg_s, kImprovedDefault);
      break;
    default:
      want_[i] = law_eq13(pl, phi, params_.dead_band_e4);
      break;
  }
  pl.law_done_tick = true;
}

void Device::end_scenario(uint8_t state, uint8_t result, uint32_t now) {
  running_ = false;
  sc_state_ = state;
  sc_result_ = result;
  sc_end_us_ = now;
  if (state_ == kDeviceRunning) state_ = kDeviceArmed;
  status_dirty_ = true;
  final_repeats_ = kFinalStatusRepeats;  // the end goes out again at STATUS_RATE_HZ: a lossy link rarely loses it
}

uint8_t Device::progress_pct() const {
  if (sc_state_ == kScenarioSettled) return 100;
  int32_t sum = 0;
  uint8_t k = 0;
  for (uint8_t i = 0; i < kMagnets; ++i) {
    const MagnetPlan& pl = plan_[i];
    if (!pl.active) continue;
    // done / total in percent with the reciprocal taken at the start (no division at the status rate)
    // done / 64 is clamped to twice the total / 64, so the product stays below 2 * 100 * 2^16
    int32_t done64 = clamp32(path_of(pl, est_.magnet(i).angle_e4) >> 6, 0, 2 * pct_total64_[i]);
    int32_t pct = pct_recip_[i] ? static_cast<int32_t>((static_cast<uint32_t>(done64) * pct_recip_[i]) >> 16)
                                : 100;
    sum += pct > 100 ? 100 : pct;
    ++k;
  }
  return static_cast<uint8_t>(k == 2 ? sum >> 1 : sum);
}

void Device::control_tick(uint32_t now) {
  uint32_t* want = want_;
  bool settled = true;
  for (uint8_t i = 0; i < kMagnets; ++i) {
    MagnetPlan& pl = plan_[i];
    if (!pl.active) {
      want[i] = 0;
      continue;
    }
    int32_t phi = est_.magnet(i).angle_e4;
    if (abs32(diff(phi, pl.target_e4)) > params_.settle_tol_e4) settled = false;
    if (pl.law_done_tick) {  // this magnet's law already ran in the previous pass (run_law)
      pl.law_done_tick = false;
      if (sc_law_ == kLawStepping && !pl.done) settled = false;
      continue;
    }
    switch (sc_law_) {
      case kLawEq11:
        want[i] = law_eq11(pl, phi);
        break;
      case kLawEq12:
        want[i] = law_eq12(pl, phi, params_.dead_band_e4);
        break;
      case kLawStepping:
        want[i] = law_stepping(pl, now, params_.step_dwell_us);
        if (!pl.done) settled = false;
        break;
      case kLawImproved:
        want[i] = law_improved(pl, phi, est_.magnet(i).velocity_mdeg_s, kImprovedDefault);
        break;
      default:
        want[i] = law_eq13(pl, phi, params_.dead_band_e4);
        break;
    }
  }
  if (settled) {
    if (!in_tol_) {
      in_tol_ = true;
      in_tol_since_us_ = now;
    }
    if (dt_us(now, in_tol_since_us_) >= static_cast<int32_t>(params_.settle_time_us)) {
      all_coils_off(now);
      end_scenario(kScenarioSettled, kResultOk, now);
      if (params_.hold_ma > 0) {
        uint32_t hold = 0;
        for (uint8_t i = 0; i < kMagnets; ++i) {
          if (plan_[i].active) hold |= hold_mask(plan_[i].attract, slot_of(plan_[i].target_e4));
        }
        uint32_t neg = (caps_ & kCapBidirectional) ? hold & hold_mask(true, slot_of(plan_[1].target_e4)) : 0;
        hold = limit_coils(hold);
        // (only energised coils' set-points are ever read; set_outputs zeroes the ones it switches off)
        for (uint32_t left = hold; left;) current_ma_[pop_lowest(&left)] = params_.hold_ma;
        set_outputs(hold, plan_[1].active ? neg : 0, now);
      }
      return;
    }
  } else {
    in_tol_ = false;
  }
  if (dt_us(now, sc_start_us_) >= static_cast<int32_t>(params_.scenario_timeout_us)) {
    all_coils_off(now);
    end_scenario(kScenarioFailed, kResultTimeout, now);
    return;
  }
  // On an H-bridge, magnet 2's coils carry a negative current (it is attracted by one); a coil both magnets
  // ask for keeps magnet 1's sign (their requests cannot both be met).
  uint32_t neg = (caps_ & kCapBidirectional) ? want[1] & ~want[0] : 0;
  uint32_t mask = limit_coils(want[0] | want[1]);
  if (mask == energised_ && (neg & mask) == negative_) return;  // nothing changes (the common case)
  // the outputs change in the next pass (phase 5): this pass has done enough
  next_mask_ = mask;
  next_negative_ = neg & mask;
  outputs_due_ = true;
}

// ---------------------------------------------------------------- coils and safety

uint32_t Device::limit_coils(uint32_t mask) const {
  // Supply limit: keep the coils nearest to a magnet (the ones that exert force), drop the farthest.
  while (popcount32(mask) > params_.max_coils_on) {
    int8_t worst = -1;
    int32_t worst_dist = -1;
    uint32_t bit = 1;
    for (uint8_t i = 0; i < kCoils; ++i, bit <<= 1) {
      if (!(mask & bit)) continue;
      int32_t d0 = abs32(diff(coil_angle(i), est_.magnet(0).angle_e4));
      int32_t d1 = abs32(diff(coil_angle(i), est_.magnet(1).angle_e4));
      int32_t d = d0 < d1 ? d0 : d1;
      if (d > worst_dist) {
        worst_dist = d;
        worst = static_cast<int8_t>(i);
      }
    }
    mask &= ~coil_bit(static_cast<uint8_t>(worst));
  }
  return mask;
}

void Device::note_coil_change(uint32_t energised, uint32_t negative, uint32_t now) {
  // SPEC 3.2.1: every change goes into the coil record with the instant the outputs were written; adding it
  // to the record (~1,700 AVR cycles at worst) is a job of its own in the next pass (record_changes)
  coils_changed_us_ = now;
  coils_dirty_ = true;
  if (rec_queued_ == sizeof rec_queue_ / sizeof rec_queue_[0]) record_changes();  // (not seen: two at most)
  Change& c = rec_queue_[rec_queued_++];
  c.time_us = now;
  c.energised = energised;
  c.negative = negative;
}

void Device::record_changes() {
  // One change per job pass (an add is up to ~1,700 AVR cycles). The set-points are the ones of now: a
  // change queued behind another in the same pass reads them too, which is exact for the changes that
  // happen together (all off, then the hold coils).
  const Change c = rec_queue_[0];
  if (--rec_queued_) rec_queue_[0] = rec_queue_[1];
  ++rec_index_;
  CoilOutputs s = {c.energised, c.negative, current_ma_};
  if (rec_open_ && rec_writer_.add(c.time_us - rec_last_us_, s)) {
    rec_last_us_ = c.time_us;
    return;
  }
  if (rec_open_) record_close();
  if (rec_ready_ >= kRecordSlots) {
    ++rec_lost_;  // the buffer is full: this change is not recorded (the host sees the index gap)
    return;
  }
  uint8_t slot = static_cast<uint8_t>(rec_head_ + rec_ready_);
  if (slot >= kRecordSlots) slot = static_cast<uint8_t>(slot - kRecordSlots);
  rec_writer_.begin(rec_buf_[slot] + FrameEncoder::kInPlace, kMaxPayload, rec_counter_++, rec_index_, rec_lost_,
                    c.time_us, static_cast<uint16_t>(params_.i_max_ma), s);
  rec_open_ = true;
  rec_open_us_ = rec_last_us_ = c.time_us;
}

void Device::record_close() {
  uint8_t slot = static_cast<uint8_t>(rec_head_ + rec_ready_);
  if (slot >= kRecordSlots) slot = static_cast<uint8_t>(slot - kRecordSlots);
  rec_len_[slot] = rec_writer_.length();
  rec_open_ = false;
  ++rec_ready_;
}

bool Device::record_due(uint32_t now) const {
  return rec_ready_ > 0 || (rec_open_ && dt_us(now, rec_open_us_) >= static_cast<int32_t>(kRecordAgeUs));
}

void Device::record_start_frame(uint32_t now) {
  (void)now;
  if (!rec_ready_) record_close();  // the open record, due by its age
  rec_enc_.begin(rec_buf_[rec_head_], kCoilRecord, tx_seq_, rec_len_[rec_head_]);
  rec_framing_ = true;  // the payload is framed by the next passes (this one chose the stream)
}

void Device::record_frame_job() {
  if (!rec_enc_.done()) {
    rec_enc_.step(kRecordStepBytes);
    return;
  }
  // framed: onto the link, in a pass of its own (the copy into the UART ring is ~12 cycles a byte)
  const uint8_t n = rec_enc_.length();
  if (hal_.tx_free(link_) >= n) {
    hal_.tx_write(link_, rec_buf_[rec_head_], n);
  } else {
    ++tx_dropped_;
  }
  ++tx_seq_;
  rec_head_ = static_cast<uint8_t>(rec_head_ + 1 == kRecordSlots ? 0 : rec_head_ + 1);
  --rec_ready_;
  rec_framing_ = false;
}

void Device::record_finish_now() {
  while (rec_framing_) record_frame_job();
}

void Device::set_outputs(uint32_t mask, uint32_t negative, uint32_t now) {
  if (state_ != kDeviceArmed && state_ != kDeviceRunning) mask = 0;  // never on unless armed
  uint8_t n_on = popcount32(mask);
  if (n_on > params_.max_coils_on) {
    // cannot happen through the callers (they limit first): refuse rather than exceed the supply
    raise_fault(kFaultSupply, n_on, now);
    return;
  }
  negative &= mask;
  if (mask == energised_ && negative == negative_) return;
  note_coil_change(mask, negative, now);
  hal_.write_coils(mask, negative);
  // the estimator and the coil guard learn the new outputs in the next job passes (jobs 10, 33): each costs
  // some hundred cycles per coil, and this pass already switched them
  drive_due_ = true;
  uint32_t off = energised_ & ~mask;  // their set-points go to 0
  energised_ = mask;
  negative_ = negative;
  while (off) current_ma_[pop_lowest(&off)] = 0;
}

void Device::all_coils_off(uint32_t now) {
  hal_.write_coils(0, 0);  // unconditionally, even if we believe they are off
  if (energised_) note_coil_change(0, 0, now);
  est_.set_drive(0, (caps_ & kCapBidirectional) ? 0x03 : 0x01);
  drive_due_ = guard_due_ = false;
  energised_ = negative_ = 0;
  memset(current_ma_, 0, sizeof current_ma_);
  memset(max_on_us_, 0, sizeof max_on_us_);
  guard_.set_energised(0, now, 0, params_);
}

void Device::raise_fault(uint8_t code, uint8_t detail, uint32_t now) {
  // Every fault de-energises every coil before its FAULT frame (SPEC 3.6), latching or not; if any was on,
  // the COIL_STATE that shows them off goes out before the FAULT.
  bool were_on = energised_ != 0;
  all_coils_off(now);
  if (were_on) {
    send_coil_state(coils_changed_us_);
    coils_dirty_ = false;
    last_coil_us_ = now;
  }
  if (running_) end_scenario(kScenarioFailed, code == kFaultMagnetLost ? kResultMagnetLost : kResultFault, now);
  if (latches(code)) {
    faults_ = static_cast<uint16_t>(faults_ | fault_bit(code));
    if (state_ != kDeviceEstop) state_ = kDeviceFault;
  }
  last_fault_code_ = code;
  last_fault_detail_ = detail;
  Fault f;
  f.device_time_us = now;
  f.code = code;
  f.detail = detail;
  send_msg(f);
}

void Device::set_truth(const int32_t angle_e4[2], const int32_t velocity_mdeg_s[2], uint32_t now) {
  if (!ideal_run()) return;
  for (uint8_t m = 0; m < kMagnets; ++m) est_.set_truth(m, angle_e4[m], velocity_mdeg_s[m], now);
}

void Device::safety_tick(uint32_t now) {
  // the energised coils' on-time and duty (CoilGuard: the off coils' buckets drain lazily)
  uint8_t coil = 0;
  uint8_t code = guard_.tick(now, params_, &coil);
  if (code) raise_fault(code, coil, now);
}

// ---------------------------------------------------------------- the loop

void Device::poll(uint32_t now, bool light) {
  // Cheap checks on every call.
  if ((state_ == kDeviceArmed || state_ == kDeviceRunning) &&
      dt_us(now, last_rx_us_) > static_cast<int32_t>(params_.watchdog_us)) {
    raise_fault(kFaultWatchdog, 0, now);
    return;
  }
  last_job_ = kJobChecks;
  if (light) return;
  // 0. the coil record being framed: it has its seq, so no other frame goes out before it
  if (rec_framing_) {
    last_job_ = kJobRecordFrame;
    record_frame_job();
    return;
  }
  // 0a. the output changes of the previous pass into the coil record
  if (rec_queued_) {
    last_job_ = kJobRecordChanges;
    record_changes();
    return;
  }
  // 0b. a frame built in the previous pass
  if (out_valid_) {
    last_job_ = kJobFlush;
    flush_outbox();
    return;
  }
  // 0b. a received command (its reply is built here and framed in the next pass)
  if (rx_pending_) {
    last_job_ = kJobCommand;
    uint8_t link = (rx_pending_ & 1) ? 0 : 1;
    rx_pending_ = static_cast<uint8_t>(rx_pending_ & ~(1u << link));
    handle_frame(link, rx_[link], rx_pending_us_[link]);
    return;
  }
  // 1. the 1 ms tick: safety limits in one poll, estimator and control law in the next
  if (dt_us(now, last_tick_us_) >= static_cast<int32_t>(kTickUs)) {
    last_job_ = kJobTick;
    last_tick_us_ = now;
    safety_tick(now);
    // a tick whose passes have not all run yet (a slow stretch of passes) finishes first: restarting it
    // would never reach the laws
    if (!control_phase_) control_phase_ = 1;
    return;
  }
  // 1a. the estimator's motion model takes the outputs set in the previous pass (~500 cycles: with the
  // output change in one pass, the worst pass of the improved law was 4,450 cycles)
  if (drive_due_) {
    last_job_ = kJobDrive;
    drive_due_ = false;
    est_.set_drive(energised_, (caps_ & kCapBidirectional) ? 0x03 : 0x01, negative_);
    guard_due_ = true;
    return;
  }
  if (guard_due_) {
    last_job_ = kJobGuard;
    guard_due_ = false;
    guard_.set_energised(energised_, coils_changed_us_, max_on_us_, params_);  // on-time from the switching
    return;
  }
  // the control tick in six job passes, each a bounded job: predict magnet 1, predict magnet 2, magnet 1's
  // law, magnet 2's law, the settle check and the supply limit, then (if they change) the outputs
  if (plans_pending_) {
    last_job_ = kJobPlan;
    if (plans_pending_ & 4) {  // the ways round first, in a pass of their own (the loop budget)
      last_job_ = kJobPlanWays;
      plans_pending_ = static_cast<uint8_t>(plans_pending_ & ~4u);
      if (running_) plan_ways();
      return;
    }
    uint8_t mg = (plans_pending_ & 1) ? 0 : 1;
    plans_pending_ = static_cast<uint8_t>(plans_pending_ & ~(1u << mg));
    if (running_) plan_magnet(mg, now);
    if (!plans_pending_) {
      // (no prediction here: the next tick's first two passes predict the magnets, one per pass)
      sc_start_us_ = now;  // the scenario's time runs from its first control tick
    }
    return;
  }
  if (outputs_due_) {
    last_job_ = kJobOutputs;
    outputs_due_ = false;
    if (running_) {
      // (only energised coils' set-points are ever read; set_outputs zeroes the ones it switches off)
      for (uint32_t left = next_mask_; left;) current_ma_[pop_lowest(&left)] = params_.i_max_ma;
      set_outputs(next_mask_, next_negative_, now);
    }
    return;
  }
  // 2. one debounced gate edge (before the control passes: the laws should see it, and its GATE_EVENT must
  // not wait behind them)
  // The GATE_EVENT is built in one pass, the estimator takes the edge in the next (each is a job of its
  // own); no further edge is taken before the estimator has this one (edges reach it in time order).
  if (edge_pending_) {
    last_job_ = kJobEstimatorEdge;
    edge_pending_ = false;
    int8_t lost = est_.on_edge(edge_.gate, edge_.blocked != 0, edge_.time_us);
    // an ideal-sensing run does not use the estimate
    if (lost >= 0 && !ideal_run() && (state_ == kDeviceArmed || state_ == kDeviceRunning)) {
      raise_fault(kFaultMagnetLost, static_cast<uint8_t>(lost), now);
    }
    return;
  }
  if (gates_.poll(now, params_.gate_debounce_us, &edge_, 1)) {
    last_job_ = kJobGateEvent;
    edge_pending_ = true;
    GateEvent g;
    g.counter = gate_counter_++;
    g.device_time_us = edge_.time_us;
    g.gate = edge_.gate;
    g.blocked = edge_.blocked;
    queue_msg(g);
    return;
  }
  if (control_phase_) {
    uint8_t phase = control_phase_;
    last_job_ = static_cast<uint8_t>(kJobPredict1 - 1 + phase);
    control_phase_ = static_cast<uint8_t>(phase == 5 ? 0 : phase + 1);
    if (phase < 3) {
      est_.predict_one(static_cast<uint8_t>(phase - 1), now);
    } else if (running_ && !plans_pending_ && phase < 5) {
      run_law(static_cast<uint8_t>(phase - 3), now);
    } else if (running_ && !plans_pending_) {
      control_tick(now);  // both laws ran: the settle check and the supply limit
    }
    return;
  }
  // 3. one step of the tilt computation (the tilt interlock does not wait for the transmitter); the roll
  // step is a whole job too (an atan2 is ~2,000 cycles: nothing else may follow it in the same pass)
  if (tilt_.pending()) {
    last_job_ = kJobTilt;
    if (!tilt_.work()) return;
    tilt_new_ = true;
    int32_t r = tilt_.roll_cdeg(), pt = tilt_.pitch_cdeg();
    if ((state_ == kDeviceArmed || state_ == kDeviceRunning) &&
        (abs32(r) > params_.tilt_limit_cdeg || abs32(pt) > params_.tilt_limit_cdeg)) {
      raise_fault(kFaultTiltLimit, 0, now);
    }
    return;
  }
  // 4. the data a command produced, after its ACK (when the transmit buffer is nearly empty)
  if ((post_ != kPostNone || post_params_) && !quiet(kPostQuietBytes)) return;
  if (post_ != kPostNone || post_params_) last_job_ = kJobPost;
  if (post_ == kPostHelloReply) {
    if (send_hello_reply(now)) post_ = kPostNone;
    return;
  }
  if (post_ == kPostScenarioStatus) {
    if (send_status(now)) post_ = kPostNone;
    return;
  }
  if (post_ == kPostParam || post_params_) {
    for (uint8_t id = 1; id <= kParamCount; ++id) {
      if (post_params_ & bit32(id)) {
        if (send_param(id)) post_params_ &= ~bit32(id);  // else: retry when the transmit buffer drained
        break;
      }
    }
    if (!post_params_) post_ = kPostNone;
    return;
  }
  // 5. one periodic stream frame
  last_job_ = kJobStream;
  stream_job(now);
}

bool Device::quiet(uint16_t bytes) {
  uint16_t cap = tx_capacity_[link_];
  uint16_t free_now = hal_.tx_free(link_);
  return free_now >= cap || cap - free_now <= bytes;
}

bool Device::stream_job(uint32_t now) {
  if (status_dirty_) {
    status_dirty_ = false;
    last_status_us_ = now;
    return send_status(now);
  }
  // a changed state in COIL_STATE, stamped with the instant of the change, at most at COIL_STATE_RATE_HZ
  // (SPEC 3.2: the states in between are in the coil record)
  if (coils_dirty_ && (!params_.coil_state_period_us ||
                       dt_us(now, last_coil_us_) >= static_cast<int32_t>(params_.coil_state_period_us))) {
    coils_dirty_ = false;
    last_coil_us_ = now;
    return send_coil_state(coils_changed_us_);
  }
  // the periodic streams and the coil record take turns so that none starves the others; they wait for a
  // quiet transmitter; the coil record goes first while half of its buffer is full (SPEC 3.2.1)
  if (!quiet(kQuietBytes)) return false;
  if (rec_ready_ >= kRecordSlots / 2) {
    record_start_frame(now);
    return true;
  }
  uint8_t s = stream_rr_;
  for (uint8_t k = 0; k < 6; ++k, s = static_cast<uint8_t>(s == 5 ? 0 : s + 1)) {
    bool due = false;
    switch (s) {
      case 0:
        due = dt_us(now, last_hb_us_) >= static_cast<int32_t>(kHeartbeatUs);
        if (due) {
          last_hb_us_ = now;
          send_heartbeat(now);
        }
        break;
      case 1:
        due = (running_ || final_repeats_) &&
              dt_us(now, last_status_us_) >= static_cast<int32_t>(params_.status_period_us);
        if (due) {
          last_status_us_ = now;
          if (!running_) --final_repeats_;
          send_status(now);
        }
        break;
      case 2:
        due = params_.coil_state_period_us &&
              dt_us(now, last_coil_us_) >= static_cast<int32_t>(params_.coil_state_period_us);
        if (due) {
          last_coil_us_ = now;
          send_coil_state(now);
        }
        break;
      case 3:
        due = params_.magnet_period_us &&
              dt_us(now, last_magnet_us_) >= static_cast<int32_t>(params_.magnet_period_us);
        if (due) {
          last_magnet_us_ = now;
          send_magnet_state(now);
        }
        break;
      case 4:
        due = tilt_new_ && (caps_ & kCapImu) && params_.tilt_period_us &&
              dt_us(now, last_tilt_us_) >= static_cast<int32_t>(params_.tilt_period_us);
        if (due) {
          last_tilt_us_ = now;
          tilt_new_ = false;
          TiltSample t;
          t.counter = tilt_counter_++;
          t.device_time_us = tilt_.time_us();
          t.roll_cdeg = tilt_.roll_cdeg();
          t.pitch_cdeg = tilt_.pitch_cdeg();
          queue_msg(t);
        }
        break;
      case 5:
        due = record_due(now);
        if (due) record_start_frame(now);
        break;
    }
    if (due) {
      stream_rr_ = static_cast<uint8_t>(s == 5 ? 0 : s + 1);
      return true;
    }
  }
  return false;
}

// ---------------------------------------------------------------- output

void Device::flush_outbox() {
  if (!out_valid_) return;
  out_valid_ = false;
  send(out_type_, out_payload_, out_len_);
}

bool Device::send(uint8_t type, const uint8_t* payload, uint8_t len) {
  if (rec_framing_) record_finish_now();  // it has the seq before this frame's (rare: a fault, a NACK)
  if (out_valid_ && payload != out_payload_) flush_outbox();  // frames leave in the order they were made
  uint8_t wire[kMaxWire];
  size_t n = encode_frame(type, tx_seq_, payload, len, wire, sizeof wire);
  ++tx_seq_;  // also for a dropped frame: the host sees the gap in seq
  if (n == 0) return false;
  if (hal_.tx_free(link_) < n) {
    ++tx_dropped_;
    return false;
  }
  hal_.tx_write(link_, wire, static_cast<uint8_t>(n));
  return true;
}

bool Device::send_heartbeat(uint32_t now) {
  DeviceHeartbeat h;
  h.device_time_us = now;
  h.state = state_;
  h.faults = faults_;
  const DecoderStats& a = rx_[0].stats();
  const DecoderStats& b = rx_[1].stats();
  h.rx_frames = static_cast<uint16_t>(a.frames + b.frames);
  h.rx_errors = static_cast<uint16_t>(a.resyncs() + b.resyncs());
  h.tx_dropped = tx_dropped_;
  queue_msg(h);
  return true;
}

bool Device::send_status(uint32_t now) {
  ScenarioStatus s;
  s.device_time_us = now;
  s.scenario = sc_id_;
  s.law = sc_law_;
  s.state = sc_state_;
  s.result = sc_result_;
  s.progress_pct = progress_pct();
  s.elapsed_us = static_cast<uint32_t>((running_ ? now : sc_end_us_) - sc_start_us_);
  s.angle1_cdeg = to_cdeg(est_.magnet(0).angle_e4);
  s.angle2_cdeg = to_cdeg(est_.magnet(1).angle_e4);
  queue_msg(s);
  return true;
}

bool Device::send_coil_state(uint32_t now) {
  CoilState c;
  c.counter = coil_counter_++;
  c.device_time_us = now;
  c.energised = energised_;
  uint8_t k = 0;
  uint32_t left = energised_;
  while (left) {
    uint8_t i = pop_lowest(&left);
    c.current_ma[k++] = test32(negative_, i) ? static_cast<int16_t>(-current_ma_[i]) : current_ma_[i];
  }
  queue_msg(c);
  return true;
}

bool Device::send_magnet_state(uint32_t now) {
  MagnetState m;
  m.counter = magnet_counter_++;
  m.device_time_us = now;
  m.angle1_cdeg = to_cdeg(est_.magnet(0).angle_e4);
  m.velocity1_ddeg_s = ddeg_s(est_.magnet(0).velocity_mdeg_s);
  m.angle2_cdeg = to_cdeg(est_.magnet(1).angle_e4);
  m.velocity2_ddeg_s = ddeg_s(est_.magnet(1).velocity_mdeg_s);
  m.flags = est_.flags();
  queue_msg(m);
  return true;
}

bool Device::send_hello_reply(uint32_t now) {
  HelloReply h;
  h.protocol = kProtocolVersion;
  h.protocol_minor = kProtocolMinor;
  h.fw_major = kFwMajor;
  h.fw_minor = kFwMinor;
  h.fw_patch = kFwPatch;
  memcpy(h.build_hash, build_hash_, 8);
  h.board = board_;
  h.coil_count = kCoils;
  h.gate_count = kGates;
  h.capabilities = caps_;
  h.device_time_us = now;
  h.max_payload = kMaxPayload;
  queue_msg(h);
  return true;
}

bool Device::send_param(uint8_t id) {
  ParamValue v;
  v.param = id;
  v.value = params_.get(id);
  // wait for room instead of dropping: a GET_PARAM answer must be complete
  if (hal_.tx_free(link_) < wire_len(ParamValue::kLen)) return false;
  queue_msg(v);
  return true;
}

}  // namespace fw
}  // namespace emass

#include "fw_estimator.h"

#include "fw_force_tables.h"
#include "fw_laws.h"  // coil_angle

namespace emass {
namespace fw {

namespace {

// Multiply-shift constants for a 1 ms step (Q16): travel_e4 = v_mdeg_s * dt / 1e5, speed decay dt / 150 ms,
// position relaxation dt / 200 ms. A 1 ms step is short against both time constants, so the Euler form of
// the exponentials in estimator.py differs from them by under 0.4%.
const uint32_t kStepUs = 1000;
const uint8_t kMaxStepsPerCall = 3;
const int16_t kTravelQ16 = 655;  // 65536 * 1000 / 100000
const int16_t kDecayQ16 = 437;   // 65536 * 1000 / 150000
const int16_t kRelaxQ16 = 328;   // 65536 * 1000 / 200000

const int32_t kBodyE4 = 2 * kHalfBody;
const uint32_t kBodyMdeg = 8594;  // kBodyE4 / 10

int32_t mul_q16(int32_t v, int16_t q16) {
  // |v| <= 6e5 and q16 < 1000 for the 1 ms constants: the product fits in 32 bits
  int32_t p = v * q16;
  return p >= 0 ? (p + 32768) >> 16 : -((-p + 32768) >> 16);
}

// At least one unit towards zero: the rounded Q16 products above would otherwise leave a small residue
// (a speed of ~0.07 deg/s, an offset of ~0.01 deg) that never decays.
int32_t towards_zero(int32_t v, int32_t step) {
  if (step == 0 && v != 0) step = v > 0 ? 1 : -1;
  return v - step;
}

int32_t clamp_speed(int32_t v) { return clamp32(v, -Estimator::kMaxSpeedMdegS, Estimator::kMaxSpeedMdegS); }

// distance / time in mdeg/s for a distance in mdeg and a time in us. In float: one soft-float division
// (~500 cycles) at an edge, where a 64-bit integer division would cost several thousand.
int32_t speed_of(uint32_t distance_mdeg, uint32_t time_us) {
  if (time_us < 20) time_us = 20;
  float s = static_cast<float>(distance_mdeg) * 1e6f / static_cast<float>(time_us);
  return s > static_cast<float>(Estimator::kMaxSpeedMdegS) ? Estimator::kMaxSpeedMdegS : static_cast<int32_t>(s);
}

namespace ft = force_tables;

int16_t coil_accel_at(uint8_t k) {
#ifdef __AVR__
  return static_cast<int16_t>(pgm_read_word(&ft::kCoilAccel[k]));
#else
  return ft::kCoilAccel[k];
#endif
}

int32_t repulsion_at(uint16_t k) {
#ifdef __AVR__
  return static_cast<int32_t>(pgm_read_dword(&ft::kRepulsion[k]));
#else
  return ft::kRepulsion[k];
#endif
}

// Magnet j's position may stay clamped against a slot's edge this long while moving into it before the
// model concludes it stopped short (estimator.py edge_grace_s: the gate edge may still be in its debounce).
const int32_t kEdgeGraceUs = 2000;

}  // namespace

void Estimator::set_model(bool on, int16_t coil_current_ma) {
  model_ = on;
  // coil table x current (mA) / (1000 mA/A * kCoilScale) as a Q16 factor (a division here, not per step)
  int32_t ma = coil_current_ma > 0 ? coil_current_ma : 0;
  coil_q12_ = static_cast<int32_t>((static_cast<uint32_t>(ma) << 12) / (1000u * ft::kCoilScale));
  clamped_[0] = clamped_[1] = false;
}

void Estimator::set_drive(uint32_t energised, uint8_t attracted, uint32_t negative) {
  drive_coils_ = energised;
  attracted_ = attracted;
  drive_n_ = 0;
  drive_negative_ = 0;
  while (energised && drive_n_ < kMaxModelCoils) {
    uint8_t c = pop_lowest(&energised);
    drive_list_[drive_n_] = c;
    drive_angle_[drive_n_] = coil_angle(c);
    // (one-way boards never have a negative coil: skip the bit test)
    if (negative && test32(negative, c)) drive_negative_ = static_cast<uint8_t>(drive_negative_ | (1u << drive_n_));
    ++drive_n_;
  }
}

int32_t Estimator::model_accel(uint8_t i, int32_t angle_e4, int32_t v, int32_t* friction_out) const {
  int32_t a = 0;
  if (drive_n_) {
    int32_t sum = 0;
    uint8_t neg = drive_negative_;  // bit k for coil k of the list, shifted along (no variable shift)
    for (uint8_t k = 0; k < drive_n_; ++k, neg = static_cast<uint8_t>(neg >> 1)) {
      int32_t dz = diff(angle_e4, drive_angle_[k]);
      // |dz| >> 11 as a byte move and a 16-bit shift (a 32-bit shift by 11 is an 11-step loop on the AVR)
      uint32_t adz = static_cast<uint32_t>(abs32(dz));
      if (adz >= (static_cast<uint32_t>(ft::kCoilLen) << ft::kCoilShift)) continue;  // beyond the support of f
      uint16_t idx = static_cast<uint16_t>(static_cast<uint16_t>(adz >> 8) >> (ft::kCoilShift - 8));
      int32_t f = coil_accel_at(static_cast<uint8_t>(idx));  // towards the coil centre (+1 magnet, I > 0)
      if (neg & 1) f = -f;
      sum += dz > 0 ? -f : f;
    }
    // |sum| <= 8 * 22914 and coil_q12_ <= 2^12 * 32 A / 16 A: the product stays below 2^31 (no 64-bit
    // arithmetic on the AVR)
    if (sum) {
      int32_t p = sum * coil_q12_;
      int32_t coil = p >= 0 ? (p >> 8) >> 4 : -(((-p) >> 8) >> 4);
      a += kPolarity[i & 1] > 0 ? coil : -coil;  // ARCHITECTURE.md: magnet 1 +1, magnet 2 -1
    }
  }
  // repulsion: pushes magnet i away from the other one along the shorter arc
  const MagnetEstimate& o = m_[i ^ 1];
  if (o.valid && !o.lost) {
    int32_t d = diff(o.angle_e4, angle_e4);  // other minus this
    uint32_t ad = static_cast<uint32_t>(abs32(d));  // < 180 deg: ad >> 8 fits 16 bits
    uint16_t idx = static_cast<uint16_t>(static_cast<uint16_t>(ad >> 8) >> (ft::kRepulsionShift - 8));
    if (idx < ft::kRepulsionLen) {
      int32_t rep = repulsion_at(static_cast<uint16_t>(idx));
      a += d > 0 ? -rep : rep;
    }
  }
  // damping b v / m
  if (v) a -= mul_q16(v, static_cast<int16_t>(ft::kDampingQ16));
  // Coulomb limit mu N / m with N = m hypot(g, v^2 / r): hypot ~ max + 3/8 min (within 7 %)
  int32_t fg = ft::kFrictionGravity;
  int32_t fc = 0;
  if (v) {
    // u <= 1953 (kMaxSpeedMdegS >> 10): (u^2 >> 8) * Q24 < 2^28
    uint16_t u = static_cast<uint16_t>(static_cast<uint16_t>(static_cast<uint32_t>(abs32(v)) >> 8) >> 2);
    uint32_t u2 = (static_cast<uint32_t>(u) * u) >> 8;
    // u2 <= 14,899 and the constant fit 16 bits: one 16 x 16-bit product (the AVR's MUL), not 32 x 32
    static_assert(ft::kCentripetalFrictionQ24 >= 0 && ft::kCentripetalFrictionQ24 < 65536, "16-bit product");
    fc = static_cast<int32_t>((static_cast<uint32_t>(static_cast<uint16_t>(u2)) *
                               static_cast<uint16_t>(ft::kCentripetalFrictionQ24)) >> 16);
  }
  int32_t hi = fc > fg ? fc : fg, lo = fc > fg ? fg : fc;
  *friction_out = hi + (lo >> 2) + (lo >> 3);
  return a;
}

void Estimator::step_model(uint8_t i, uint8_t n) {
  // estimator.py _predict_model: semi-implicit Euler over n whole milliseconds (the forces evaluated once:
  // a late pass catches up in one go instead of costing n evaluations); friction can stop a magnet but
  // never push it
  MagnetEstimate& m = m_[i];
  int32_t v = m.velocity_mdeg_s;
  int32_t mu = 0;
  int32_t a = model_accel(i, m.angle_e4, v, &mu);
  if (!(v == 0 && abs32(a) <= mu)) {  // static friction holds a magnet at rest
    int8_t dir = v != 0 ? (v > 0 ? 1 : -1) : (a > 0 ? 1 : -1);
    int32_t dv = a - (dir > 0 ? mu : -mu);
    int32_t v_new = v;
    for (uint8_t k = 0; k < n; ++k) v_new += dv;
    if (v != 0 && ((v_new > 0 && v < 0) || (v_new < 0 && v > 0)) && abs32(a) <= mu) v_new = 0;
    v = clamp_speed(v_new);
  }
  m.velocity_mdeg_s = v;
  int32_t travel = mul_q16(v, kTravelQ16);
  int32_t angle = m.angle_e4;
  for (uint8_t k = 0; k < n; ++k) angle += travel;
  if (m.in_gate >= 0) {
    int32_t g = gate_angle(static_cast<uint8_t>(m.in_gate));
    int32_t off = clamp32(diff(angle, g), -kHalfBody, kHalfBody);
    m.angle_e4 = wrap(g + off);
    clamped_[i] = false;
    return;
  }
  int32_t centre = coil_angle(slot_of(m.angle_e4));
  int32_t off = diff(angle, centre);
  if (off > kSlotHalfWidth || off < -kSlotHalfWidth) {
    off = clamp32(off, -kSlotHalfWidth, kSlotHalfWidth);
    // between two gates it would have blocked one by now; its edge may still be in its debounce: keep the
    // speed that long, then conclude it stopped short
    if ((v > 0 && off > 0) || (v < 0 && off < 0)) {
      if (!clamped_[i]) {
        clamped_[i] = true;
        clamped_since_us_[i] = m.last_update_us;
      } else if (dt_us(m.last_update_us, clamped_since_us_[i]) > kEdgeGraceUs) {
        m.velocity_mdeg_s = 0;
      }
    }
  } else {
    clamped_[i] = false;
  }
  m.angle_e4 = wrap(centre + off);
}

void Estimator::set_truth(uint8_t i, int32_t angle_e4, int32_t velocity_mdeg_s, uint32_t now_us) {
  MagnetEstimate& m = m_[i % kMagnets];
  m.angle_e4 = angle_e4;
  m.velocity_mdeg_s = velocity_mdeg_s;
  m.valid = true;
  m.lost = false;
  m.last_update_us = now_us;
}

void Estimator::reset(int32_t angle1_e4, int32_t angle2_e4, uint32_t now_us) {
  int32_t a[kMagnets] = {angle1_e4, angle2_e4};
  for (uint8_t i = 0; i < kMagnets; ++i) {
    MagnetEstimate& m = m_[i];
    m.angle_e4 = wrap(a[i]);
    m.velocity_mdeg_s = 0;
    m.valid = true;
    m.lost = false;
    m.in_gate = -1;
    m.entry_dir = 0;
    m.last_block_gate = -1;
    m.last_clear_gate = -1;
    m.last_clear_dir = 0;
    m.alt_valid = false;
    m.alt_angle_e4 = 0;
    m.last_clear_time_us = now_us;
    m.entry_known = false;
    m.drive_us = 0;
    m.entry_time_us = now_us;
    m.entry_speed_mdeg_s = 0;
    m.last_block_time_us = now_us;
    m.last_update_us = now_us;
  }
  stats_.edges = stats_.passes = stats_.reversals = stats_.corrected = stats_.inconsistent = 0;
}

uint8_t Estimator::flags() const {
  uint8_t f = 0;
  for (uint8_t i = 0; i < kMagnets; ++i) {
    if (m_[i].valid && !m_[i].lost) f |= static_cast<uint8_t>(i ? emass::kMagnet2Valid : emass::kMagnet1Valid);
    if (m_[i].lost) f |= static_cast<uint8_t>(i ? emass::kMagnet2Lost : emass::kMagnet1Lost);
  }
  return f;
}

int8_t Estimator::drive_sign(uint8_t i) const {
  // Force along the entry direction of magnet i, which is in the beam of gate g between coils g and g+1:
  // an attracted magnet is pulled to the energised coil's centre, a pushed one away from it.
  const MagnetEstimate& m = m_[i];
  if (m.in_gate < 0 || !drive_coils_) return 0;
  uint8_t g = static_cast<uint8_t>(m.in_gate);
  bool below = test32(drive_coils_, g);                                  // coil g, at lower angle
  bool above = test32(drive_coils_, static_cast<uint8_t>((g + 1) % kCoils));  // coil g+1
  int8_t f = static_cast<int8_t>((above ? 1 : 0) - (below ? 1 : 0));  // towards increasing angle if attracted
  if (!(attracted_ & (i ? 2 : 1))) f = static_cast<int8_t>(-f);
  return m.entry_dir < 0 ? static_cast<int8_t>(-f) : f;
}

void Estimator::step(MagnetEstimate& m, uint32_t dt) {
  (void)dt;  // always kStepUs: predict() advances in whole steps
  int32_t travel = mul_q16(m.velocity_mdeg_s, kTravelQ16);
  int32_t decay = mul_q16(m.velocity_mdeg_s, kDecayQ16);
  int16_t relax_q16 = kRelaxQ16;
  m.velocity_mdeg_s = towards_zero(m.velocity_mdeg_s, decay);
  int32_t angle = m.angle_e4 + travel;
  if (m.in_gate >= 0) {
    // inside a beam the centre is within half a body length of the gate
    int32_t g = gate_angle(static_cast<uint8_t>(m.in_gate));
    int32_t off = clamp32(diff(angle, g), -kHalfBody, kHalfBody);
    m.angle_e4 = wrap(g + off);
  } else {
    int32_t centre = coil_angle(slot_of(m.angle_e4));
    int32_t off = clamp32(diff(angle, centre), -kSlotHalfWidth, kSlotHalfWidth);
    if (abs32(m.velocity_mdeg_s) < kRestSpeedMdegS) off = towards_zero(off, mul_q16(off, relax_q16));
    m.angle_e4 = wrap(centre + off);
  }
}

void Estimator::predict_one(uint8_t i, uint32_t now_us) {
  // Whole 1 ms steps only (the remainder waits for the next call): the per-step constants then need no
  // division. An edge sets its magnet's position exactly, so nothing is lost at edges.
  {
    MagnetEstimate& m = m_[i & 1];
    int32_t dt = dt_us(now_us, m.last_update_us);
    if (dt < static_cast<int32_t>(kStepUs)) return;
    if (m.lost || !m.valid) {
      m.last_update_us = now_us;
      return;
    }
    // After a long gap (a stalled loop, a reset estimate) the speed has long decayed: do not replay it.
    // (With the model too: a gap that long means no control ran, so no coil state is worth replaying.)
    if (dt > 20 * static_cast<int32_t>(kStepUs)) {
      if (m.in_gate >= 0) m.drive_us += drive_sign(i) * dt;
      m.velocity_mdeg_s = 0;
      m.last_update_us = now_us - kStepUs;
      dt = static_cast<int32_t>(kStepUs);
    }
    // at most kMaxStepsPerCall steps: a late call catches up over the next ones instead of stretching one
    // main-loop pass (each step costs a few hundred AVR cycles)
    if (model_) {
      uint8_t n = 0;
      while (n < kMaxStepsPerCall && dt >= static_cast<int32_t>(kStepUs)) {
        ++n;
        dt -= static_cast<int32_t>(kStepUs);
      }
      // n <= kMaxStepsPerCall: additions, not 32-bit products
      int8_t sign = m.in_gate >= 0 ? drive_sign(i) : 0;
      const int32_t step_us = static_cast<int32_t>(kStepUs);
      const int32_t drive_step = sign > 0 ? step_us : (sign < 0 ? -step_us : 0);
      for (uint8_t k = 0; k < n; ++k) {
        m.drive_us += drive_step;
        m.last_update_us += kStepUs;
      }
      step_model(i & 1, n);
      return;
    }
    for (uint8_t n = 0; n < kMaxStepsPerCall && dt >= static_cast<int32_t>(kStepUs); ++n) {
      if (m.in_gate >= 0) m.drive_us += drive_sign(i) * static_cast<int32_t>(kStepUs);
      {
        step(m, kStepUs);
      }
      m.last_update_us += kStepUs;
      dt -= static_cast<int32_t>(kStepUs);
    }
  }
}

int8_t Estimator::on_edge(uint8_t gate, bool blocked, uint32_t time_us) {
  gate &= kGates - 1;
  // No predict() here (estimator.py predicts first): the firmware predicts every millisecond, so the
  // estimates are at most 1 ms old, and an edge sets its own magnet's position exactly.
  ++stats_.edges;
  if (blocked) return on_blocked(gate, time_us);
  on_cleared(gate, time_us);
  return -1;
}

int8_t Estimator::on_blocked(uint8_t gate, uint32_t t) {
  // Candidates: a live magnet not in a beam whose slot borders this gate (slot k lies between gate k-1 and
  // gate k); the nearest wins.
  int32_t g_deg = gate_angle(gate);
  int8_t best = -1;
  int8_t best_dir = 0;
  int32_t best_dist = 0;
  for (uint8_t pass = 0; pass < 2 && best < 0; ++pass) {
    for (uint8_t i = 0; i < kMagnets; ++i) {
      const MagnetEstimate& m = m_[i];
      if (m.lost || m.in_gate >= 0) continue;
      // first the estimates, then (only if none fits) the alternative sides of the last cleared gates
      if (pass == 1 && !m.alt_valid) continue;
      int32_t a = pass == 0 ? m.angle_e4 : m.alt_angle_e4;
      uint8_t slot = slot_of(a);
      int8_t dir;
      if (slot == gate) {
        dir = +1;
      } else if (slot == (gate + 1) % kCoils) {
        dir = -1;
      } else {
        continue;
      }
      int32_t dist = abs32(diff(a, g_deg));
      if (best < 0 || dist < best_dist) {
        best = static_cast<int8_t>(i);
        best_dir = dir;
        best_dist = dist;
      }
    }
    if (best >= 0 && pass == 1) {
      // the last clear's pass/reversal guess was wrong: the magnet left that gate on the other side
      MagnetEstimate& m = m_[best];
      ++stats_.corrected;
      m.angle_e4 = m.alt_angle_e4;
      m.last_clear_dir = static_cast<int8_t>(-m.last_clear_dir);
    }
  }
  if (best < 0) return inconsistent(gate);
  MagnetEstimate& m = m_[best];
  int32_t speed = abs32(m.velocity_mdeg_s);
  // the model's speed is current; a transit time is an average over the slot or pitch behind it (and its
  // float division is not computed when the model's speed is taken)
  bool model_along =
      model_ && ((m.velocity_mdeg_s > 0 && best_dir > 0) || (m.velocity_mdeg_s < 0 && best_dir < 0));
  m.entry_known = true;
  if (m.last_clear_gate >= 0 && m.last_clear_dir == best_dir &&
      (m.last_clear_gate + best_dir + kGates) % kGates == gate) {
    // it crossed the slot from the neighbouring gate's beam to this one: 11.25 - 8.594 degrees
    int32_t dt = dt_us(t, m.last_clear_time_us);
    if (dt > 0 && !model_along) speed = speed_of(2656, static_cast<uint32_t>(dt));
  } else if (m.last_clear_gate < 0 && m.last_block_gate >= 0 &&
             (m.last_block_gate + best_dir + kGates) % kGates == gate) {
    // blocked the neighbouring gate before without a clear seen since: one gate pitch (estimator.py)
    int32_t dt = dt_us(t, m.last_block_time_us);
    if (dt > 0 && !model_along) speed = speed_of(11250, static_cast<uint32_t>(dt));
  } else {
    m.entry_known = false;  // a re-entry after turning back in the slot, or the first move from rest
  }
  if (model_along) m.entry_known = true;  // speed is the model's (above)
  m.drive_us = 0;
  m.in_gate = static_cast<int8_t>(gate);
  m.entry_dir = best_dir;
  m.entry_time_us = t;
  m.entry_speed_mdeg_s = speed;
  m.velocity_mdeg_s = best_dir * speed;
  m.angle_e4 = wrap(g_deg - best_dir * kHalfBody);
  m.last_block_gate = static_cast<int8_t>(gate);
  m.last_block_time_us = t;
  m.last_update_us = t;
  m.alt_valid = false;
  m.last_clear_gate = -1;
  return -1;
}

void Estimator::on_cleared(uint8_t gate, uint32_t t) {
  int8_t owner = -1;
  for (uint8_t i = 0; i < kMagnets; ++i) {
    if (m_[i].in_gate == static_cast<int8_t>(gate)) owner = static_cast<int8_t>(i);
  }
  if (owner < 0) {
    // a clear without a block we attributed: a missed edge, not proof of anything yet
    ++stats_.inconsistent;
    return;
  }
  MagnetEstimate& m = m_[owner];
  int32_t blocked_us = dt_us(t, m.entry_time_us);
  if (blocked_us < 1) blocked_us = 1;
  // Passing the beam means travelling one body length in the time it stayed blocked; a reversal inside the
  // beam travels at most v*T/4 <= L. Taken as a pass while entry_speed * T <= 2 L (estimator.py, _on_cleared).
  // v * T in mdeg (float: one multiplication, where 64-bit integers would cost thousands of AVR cycles),
  // computed only by the dead-reckoning rules that use it
  const float L = static_cast<float>(kBodyMdeg);
  int32_t quarter = blocked_us >> 2;
  bool passed;
  if (model_) {
    // the model followed the magnet through the beam: which side of it is it on now? (estimator.py)
    passed = (diff(m.angle_e4, gate_angle(gate)) > 0) == (m.entry_dir > 0);
  } else if (m.drive_us > quarter) {
    passed = true;  // driven along its entry direction: it cannot have turned back
  } else if (m.entry_known) {
    float vt = static_cast<float>(m.entry_speed_mdeg_s) * static_cast<float>(blocked_us) * 1e-6f;
    passed = vt >= 0.7f * L && vt <= 2.0f * L;  // coasting or braked: a pass covers L with L <= v T <= 2 L
  } else if (m.drive_us < -quarter) {
    passed = false;  // slow re-entry against a braking coil
  } else {
    float vt = static_cast<float>(m.entry_speed_mdeg_s) * static_cast<float>(blocked_us) * 1e-6f;
    passed = vt <= 2.0f * L;  // estimator.py's rule
  }
  int8_t dir = passed ? m.entry_dir : static_cast<int8_t>(-m.entry_dir);
  int32_t speed;
  if (passed) {
    ++stats_.passes;
    bool along = (m.velocity_mdeg_s > 0 && dir > 0) || (m.velocity_mdeg_s < 0 && dir < 0);
    speed = model_ && along ? abs32(m.velocity_mdeg_s) : speed_of(kBodyMdeg, static_cast<uint32_t>(blocked_us));
  } else {
    ++stats_.reversals;
    if (model_) {
      // estimator.py: under the (nearly constant) deceleration a of the beam, in and out took T = 2 v / a,
      // so v >= a T / 2; and a conservative field returns it about as fast as it came (friction aside)
      int32_t mu = 0;
      int32_t a = model_accel(static_cast<uint8_t>(owner), m.angle_e4, 0, &mu);
      int32_t decel = (m.entry_dir > 0 ? -a : a) + mu;  // mdeg/s per ms
      if (decel < 0) decel = 0;
      float v_out = static_cast<float>(decel) * static_cast<float>(blocked_us) * 0.0005f;
      speed = v_out > static_cast<float>(m.entry_speed_mdeg_s) ? static_cast<int32_t>(v_out) : m.entry_speed_mdeg_s;
    } else {
      speed = m.entry_speed_mdeg_s / 2;
    }
  }
  m.in_gate = -1;
  m.velocity_mdeg_s = clamp_speed(dir * speed);
  // trailing face at the beam; one unit into the new slot so that slot_of() is unambiguous
  m.angle_e4 = wrap(gate_angle(gate) + dir * (kHalfBody + 1));
  m.alt_angle_e4 = wrap(gate_angle(gate) - dir * (kHalfBody + 1));
  m.alt_valid = true;
  m.last_clear_gate = static_cast<int8_t>(gate);
  m.last_clear_dir = dir;
  m.last_clear_time_us = t;
  m.last_update_us = t;
}

int8_t Estimator::inconsistent(uint8_t gate) {
  ++stats_.inconsistent;
  int32_t g_deg = gate_angle(gate);
  int8_t best = -1;
  int32_t best_dist = 0;
  for (uint8_t i = 0; i < kMagnets; ++i) {
    if (m_[i].lost) continue;
    int32_t dist = abs32(diff(m_[i].angle_e4, g_deg));
    if (best < 0 || dist < best_dist) {
      best = static_cast<int8_t>(i);
      best_dist = dist;
    }
  }
  if (best < 0) return -1;
  m_[best].lost = true;
  m_[best].valid = false;
  m_[best].in_gate = -1;
  return best;
}

}  // namespace fw
}  // namespace emass

#include "fw_estimator.h"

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

}  // namespace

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
    if (dt > 20 * static_cast<int32_t>(kStepUs)) {
      if (m.in_gate >= 0) m.drive_us += drive_sign(i) * dt;
      m.velocity_mdeg_s = 0;
      m.last_update_us = now_us - kStepUs;
      dt = static_cast<int32_t>(kStepUs);
    }
    // at most kMaxStepsPerCall steps: a late call catches up over the next ones instead of stretching one
    // main-loop pass (each step costs a few hundred AVR cycles)
    for (uint8_t n = 0; n < kMaxStepsPerCall && dt >= static_cast<int32_t>(kStepUs); ++n) {
      if (m.in_gate >= 0) m.drive_us += drive_sign(i) * static_cast<int32_t>(kStepUs);
      step(m, kStepUs);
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
  m.entry_known = true;
  if (m.last_clear_gate >= 0 && m.last_clear_dir == best_dir &&
      (m.last_clear_gate + best_dir + kGates) % kGates == gate) {
    // it crossed the slot from the neighbouring gate's beam to this one: 11.25 - 8.594 degrees
    int32_t dt = dt_us(t, m.last_clear_time_us);
    if (dt > 0) speed = speed_of(2656, static_cast<uint32_t>(dt));
  } else if (m.last_clear_gate < 0 && m.last_block_gate >= 0 &&
             (m.last_block_gate + best_dir + kGates) % kGates == gate) {
    // blocked the neighbouring gate before without a clear seen since: one gate pitch (estimator.py)
    int32_t dt = dt_us(t, m.last_block_time_us);
    if (dt > 0) speed = speed_of(11250, static_cast<uint32_t>(dt));
  } else {
    m.entry_known = false;  // a re-entry after turning back in the slot, or the first move from rest
  }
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
  // v * T in mdeg (float: one multiplication, where 64-bit integers would cost thousands of AVR cycles)
  float vt = static_cast<float>(m.entry_speed_mdeg_s) * static_cast<float>(blocked_us) * 1e-6f;
  const float L = static_cast<float>(kBodyMdeg);
  int32_t quarter = blocked_us >> 2;
  bool passed;
  if (m.drive_us > quarter) {
    passed = true;  // driven along its entry direction: it cannot have turned back
  } else if (m.entry_known) {
    passed = vt >= 0.7f * L && vt <= 2.0f * L;  // coasting or braked: a pass covers L with L <= v T <= 2 L
  } else if (m.drive_us < -quarter) {
    passed = false;  // slow re-entry against a braking coil
  } else {
    passed = vt <= 2.0f * L;  // estimator.py's rule
  }
  int8_t dir = passed ? m.entry_dir : static_cast<int8_t>(-m.entry_dir);
  int32_t speed;
  if (passed) {
    ++stats_.passes;
    speed = speed_of(kBodyMdeg, static_cast<uint32_t>(blocked_us));
  } else {
    ++stats_.reversals;
    speed = m.entry_speed_mdeg_s / 2;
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

#include "fw_laws.h"

#ifdef __AVR__
#include <avr/pgmspace.h>
#endif

namespace emass {
namespace fw {

namespace {
#define EMASS_C(i) (static_cast<int32_t>(i) * kPitch)
#ifdef __AVR__
const int32_t kCoilAngle[kCoils] PROGMEM = {
#else
const int32_t kCoilAngle[kCoils] = {
#endif
    EMASS_C(0),  EMASS_C(1),  EMASS_C(2),  EMASS_C(3),  EMASS_C(4),  EMASS_C(5),  EMASS_C(6),  EMASS_C(7),
    EMASS_C(8),  EMASS_C(9),  EMASS_C(10), EMASS_C(11), EMASS_C(12), EMASS_C(13), EMASS_C(14), EMASS_C(15),
    EMASS_C(16), EMASS_C(17), EMASS_C(18), EMASS_C(19), EMASS_C(20), EMASS_C(21), EMASS_C(22), EMASS_C(23),
    EMASS_C(24), EMASS_C(25), EMASS_C(26), EMASS_C(27), EMASS_C(28), EMASS_C(29), EMASS_C(30), EMASS_C(31)};
#undef EMASS_C
}  // namespace

int32_t coil_angle(uint8_t coil) {
#ifdef __AVR__
  return static_cast<int32_t>(pgm_read_dword(&kCoilAngle[coil & (kCoils - 1)]));
#else
  return kCoilAngle[coil & (kCoils - 1)];
#endif
}

namespace {

const int32_t kQuarterTurn = kTurn / 4;

uint8_t target_coil(const MagnetPlan& plan) {
  // the last coil of the sequence that is not past the target; the target slot if the sequence is empty
  uint8_t best = slot_of(plan.target_e4);
  int32_t pd = path_of(plan, plan.target_e4);
  for (uint8_t j = 0; j < plan.n; ++j) {
    if (path_of(plan, coil_angle(plan.coils[j])) <= pd + kHalfPitch) best = plan.coils[j];
  }
  return best;
}

uint8_t neighbour(uint8_t coil, int8_t step) { return static_cast<uint8_t>((coil + kCoils + step) & (kCoils - 1)); }

}  // namespace

int32_t path_of(const MagnetPlan& plan, int32_t a_e4) {
  int32_t d = a_e4 - plan.start_e4;
  if (plan.dir < 0) d = -d;  // not a multiplication: that is a libgcc call on the AVR
  return wrap(d + kQuarterTurn) - kQuarterTurn;
}

void travel_dirs(const int32_t from_e4[2], const int32_t to_e4[2], int8_t dir[2]) {
  // unwrapped: magnet 2 is gap ahead of magnet 1; moves x, y keep x < gap + y < x + kTurn (linear in the
  // ends, so it holds all the way if it holds at both); each move is its offset mod kTurn, or that - kTurn
  int32_t gap = wrap(from_e4[1] - from_e4[0]);
  int32_t x0 = wrap(to_e4[0] - from_e4[0]), y0 = wrap(to_e4[1] - from_e4[1]);
  int32_t best = -1;
  dir[0] = dir[1] = 0;
  for (uint8_t k = 0; k < 4; ++k) {
    int32_t x = (k & 1) && x0 ? x0 - kTurn : x0;
    int32_t y = (k & 2) && y0 ? y0 - kTurn : y0;
    if (((k & 1) && !x0) || ((k & 2) && !y0)) continue;
    int32_t d = gap + y - x;
    if (d <= 0 || d >= kTurn) continue;
    int32_t cost = (x < 0 ? -x : x) + (y < 0 ? -y : y);
    if (best >= 0 && cost >= best) continue;
    best = cost;
    dir[0] = static_cast<int8_t>(x > 0 ? 1 : (x < 0 ? -1 : 0));
    dir[1] = static_cast<int8_t>(y > 0 ? 1 : (y < 0 ? -1 : 0));
  }
  if (best < 0) {  // (targets in the wrong order: the shortest way each)
    for (uint8_t m = 0; m < 2; ++m) {
      int32_t e = diff(to_e4[m], from_e4[m]);
      dir[m] = static_cast<int8_t>(e > 0 ? 1 : (e < 0 ? -1 : 0));
    }
  }
}

void fill_sequence(MagnetPlan& plan, int32_t from_e4) {
  plan.n = 0;
  uint8_t c = slot_of(from_e4);
  uint8_t last = slot_of(plan.target_e4);
  if (c != last) c = neighbour(c, plan.dir);
  for (uint8_t k = 0; k < kCoils && plan.n < kMaxSequence - 1; ++k) {
    plan.coils[plan.n++] = c;
    if (c == last) break;
    c = neighbour(c, plan.dir);
  }
  plan.n_steps = plan.n;
  plan.coils[plan.n++] = neighbour(last, plan.dir);
  finish_plan(plan);
}

void finish_plan(MagnetPlan& plan) {
  uint32_t m = 0;
  for (uint8_t j = 0; j < plan.n; ++j) m |= coil_bit(plan.coils[j]);
  if (!plan.attract && plan.n) {
    // A pushed magnet is moved by the coils behind it and braked by the ones ahead of it: the two before
    // the sequence's first coil (its start slot and the one behind) and the two after its last take part.
    m |= coil_bit(neighbour(plan.coils[0], static_cast<int8_t>(-plan.dir)));
    m |= coil_bit(neighbour(plan.coils[0], static_cast<int8_t>(-2 * plan.dir)));
    m |= coil_bit(neighbour(plan.coils[plan.n - 1], plan.dir));
    m |= coil_bit(neighbour(plan.coils[plan.n - 1], static_cast<int8_t>(2 * plan.dir)));
  }
  plan.members = m;
}

uint32_t law_eq11(const MagnetPlan& plan, int32_t phi_m_e4) {
  // eq. (11): i_c = i_max while phi_m < phi_c, else 0 (the coil is the target coil)
  uint8_t c = target_coil(plan);
  int32_t pm = path_of(plan, phi_m_e4);
  int32_t pc = path_of(plan, coil_angle(c));
  if (plan.attract) return pm < pc ? coil_bit(c) : 0;
  // pushed magnet: the coil behind the target pushes it forward until it reaches the target
  uint8_t behind = neighbour(c, static_cast<int8_t>(-plan.dir));
  return pm < pc ? coil_bit(behind) : 0;
}

uint32_t law_eq12(const MagnetPlan& plan, int32_t phi_m_e4, int32_t dead_band_e4) {
  // eq. (12): i_c = i_max unless |phi_m - phi_c| <= dphi (the coil is the target coil)
  uint8_t c = target_coil(plan);
  int32_t pm = path_of(plan, phi_m_e4);
  int32_t pc = path_of(plan, coil_angle(c));
  bool on = pm < pc - dead_band_e4 || pm > pc + dead_band_e4;
  if (!on) return 0;
  return hold_mask(plan.attract, c);
}

uint32_t law_eq13(const MagnetPlan& plan, int32_t phi_m_e4, int32_t dead_band_e4) {
  // eq. (13): i_c = i_max if (phi_m < phi_c and phi_m < phi_d - dphi) or (phi_m > phi_c and phi_m > phi_d + dphi)
  int32_t pm = path_of(plan, phi_m_e4);
  int32_t pd = path_of(plan, plan.target_e4);
  bool before_target = pm < pd - dead_band_e4;
  bool past_target = pm > pd + dead_band_e4;
  if (!before_target && !past_target) return 0;
  // Only coils within one pitch of the magnet can be on (farther ones exert no useful force): the slot's
  // coil and its two neighbours, if they take part (plan.members). Three evaluations instead of a loop over
  // the sequence: this runs every millisecond on the AVR.
  uint32_t mask = 0;
  uint8_t slot = slot_of(phi_m_e4);
  for (int8_t k = -1; k <= 1; ++k) {
    uint8_t coil = neighbour(slot, k);
    uint32_t bit = coil_bit(coil);
    if (!(plan.members & bit)) continue;
    int32_t pc = path_of(plan, coil_angle(coil));
    if (abs32(pm - pc) > kPitch) continue;  // out of reach
    bool on;
    if (plan.attract) {
      on = (pm < pc && before_target) || (pm > pc && past_target);
    } else {
      // a pushed magnet moves away from the coil centre: forward from a coil behind it, back from one ahead
      on = (pm > pc && before_target) || (pm < pc && past_target);
    }
    if (on) mask |= bit;
  }
  return mask;
}

uint32_t law_stepping(MagnetPlan& plan, uint32_t now_us, uint32_t dwell_us) {
  if (plan.n_steps == 0) return 0;
  uint8_t last = static_cast<uint8_t>(plan.n_steps - 1);
  while (!plan.done && dt_us(now_us, plan.step_started_us) >= static_cast<int32_t>(dwell_us)) {
    if (plan.step_index >= last) {
      plan.done = true;
      break;
    }
    ++plan.step_index;
    plan.step_started_us += dwell_us;
  }
  return hold_mask(plan.attract, plan.coils[plan.step_index]);
}

const ImprovedTuning kImprovedDefault = {515662, 8594, 2865, 11459, 14324};


uint32_t law_improved(MagnetPlan& plan, int32_t phi_m_e4, int32_t v_mdeg_s, const ImprovedTuning& k) {
  // step 1: the error along the plan's way round (the magnets cannot pass each other, so the shortest way
  // can be the wrong one), as an angle
  int32_t e = path_of(plan, plan.target_e4) - path_of(plan, phi_m_e4);
  if (plan.dir < 0) e = -e;
  int32_t ae = abs32(e);
  // step 2: hold near the target
  if (plan.holding) {
    if (ae > k.hold_exit_e4) plan.holding = false;
  } else if (ae < k.hold_enter_e4 && abs32(v_mdeg_s) < k.hold_enter_mdeg_s) {
    plan.holding = true;
  }
  if (plan.holding) return hold_mask(plan.attract, slot_of(plan.target_e4));
  // step 3: drive or brake (v^2 against 2 a_b |e| in 64-bit integers: no square root, no division)
  int8_t u = e >= 0 ? 1 : -1;
  int64_t v = v_mdeg_s;
  bool away = (v_mdeg_s > 0 && u < 0) || (v_mdeg_s < 0 && u > 0);
  int8_t sigma = (away || v * v < k.brake_k * ae) ? u : static_cast<int8_t>(-u);
  // step 4: a pulled magnet needs the coils ahead in direction sigma, a pushed one the coils behind it
  int8_t side = plan.attract ? sigma : static_cast<int8_t>(-sigma);
  // x = phi / P; sigma > 0: k = floor(x + w/P) + 1; sigma < 0: k = ceil(x - w/P) - 1 (indices mod 32),
  // with pitches_in() (no division); the negative case is shifted up by one turn (32 pitches).
  int32_t phi = wrap(phi_m_e4);
  int32_t base;
  if (side > 0) {
    base = static_cast<int32_t>(pitches_in(phi + k.switch_ahead_e4)) + 1;
  } else {
    int32_t a = phi - k.switch_ahead_e4 + kTurn;  // in [kTurn - w, 2 kTurn)
    int32_t f = pitches_in(a);
    int32_t ceil_a = f * kPitch == a ? f : f + 1;
    base = ceil_a - kCoils - 1;
  }
  uint8_t c0 = static_cast<uint8_t>(((base % kCoils) + kCoils) % kCoils);
  return coil_bit(c0) | coil_bit(neighbour(c0, side));
}

uint32_t hold_mask(bool attract, uint8_t coil) {
  if (attract) return coil_bit(coil);
  return coil_bit(neighbour(coil, -1)) | coil_bit(neighbour(coil, +1));
}

}  // namespace fw
}  // namespace emass

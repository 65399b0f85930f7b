// Coil control laws: the paper's eqs. (11), (12), (13) and the prototype's stepping (Section 6).
//
// A law decides, for one magnet, which coils of its sequence to energise from the estimated position phi_m,
// each coil centre phi_c and the desired position phi_d. All comparisons are made in *path coordinates*
// p = dir * (phi - phi_start), so "phi_m < phi_c" of the paper reads "the magnet has not yet reached the coil
// centre in its direction of travel", whichever way round the circle the sequence goes.
//
// Polarity (ARCHITECTURE.md): a positive current attracts magnet 1 and repels magnet 2. The paper's laws are
// written for an attracted magnet. On this board's unidirectional drivers magnet 2 can only be pushed, so its
// laws are the same inequalities with the force direction reversed (a coil pushes it forward when the magnet
// is *past* the coil centre), and "pull it to coil d" becomes "push it from coils d-1 and d+1". On a
// bidirectional (H-bridge) driver both magnets use the attracting form with a polarity-signed current.
#ifndef EMASS_FW_LAWS_H
#define EMASS_FW_LAWS_H

#include <stdint.h>

#include "fw_geometry.h"

namespace emass {
namespace fw {

const uint8_t kMaxSequence = 33;  // a sequence visits each coil at most once (+1 past the target for braking)

// What one magnet is asked to do in a scenario.
struct MagnetPlan {
  bool active;         // false: this magnet stays where it is, its coils stay off
  bool attract;        // true: positive current attracts it (magnet 1, or any magnet on an H-bridge)
  int8_t dir;          // +1 increasing angle, -1 decreasing
  int32_t start_e4;    // estimate when the scenario started (origin of the path coordinate)
  int32_t target_e4;   // phi_d
  uint8_t n;           // coils[0..n) in the order they are to be used
  uint8_t n_steps;     // coils[0..n_steps) are the stepping law's stops (n minus an appended braking coil)
  uint32_t members;    // bit c: coil c takes part in eq. 13 (the sequence, plus a pushed magnet's extras)
  uint8_t coils[kMaxSequence];
  // stepping state
  uint8_t step_index;
  uint32_t step_started_us;
  bool done;     // stepping: the last coil's dwell is over (it stays on, holding, as on the prototype)
  bool holding;  // improved law: in its holding mode
  bool law_done_tick;  // Device: the law already ran for this control tick
};

// Tuning of the improved law (sim_backend/physics/dynamics.py ImprovedParams), in firmware units.
// 1 e4 of arc at r = 0.2 m is 0.349 um; 1 mdeg/s is 3.49 um/s.
struct ImprovedTuning {
  int64_t brake_k;           // 2 a_b in mdeg^2/s^2 per e4: a_b = 9 m/s^2 = 2578.3 deg/s^2 -> 515662
  int32_t switch_ahead_e4;   // w = 3 mm -> 8594
  int32_t hold_enter_e4;     // 1 mm -> 2865
  int32_t hold_exit_e4;      // 4 mm -> 11459
  int32_t hold_enter_mdeg_s; // 0.05 m/s -> 14324
};
extern const ImprovedTuning kImprovedDefault;

// Path coordinate of angle a for a plan: dir * (a - start) wrapped into [-90, 270) degrees, so that
// overshoot behind the start and any travel up to three quarters of a turn stay ordered.
int32_t path_of(const MagnetPlan& plan, int32_t a_e4);

// Fills the sequence of coils "on the way" from `from` to `target` in direction dir (from the coil after
// the magnet's slot up to the target's slot) and one coil past the target, as the paper's Section 3.3.3
// lets it help braking.
void fill_sequence(MagnetPlan& plan, int32_t from_e4);

// The way round for each magnet from from_e4 to to_e4 without passing the other (the tube keeps them in
// order): of the four combinations of directions, the valid one with the least travel. dir 0: no travel.
void travel_dirs(const int32_t from_e4[2], const int32_t to_e4[2], int8_t dir[2]);

// Computes plan.members from plan.coils (call after filling the sequence).
void finish_plan(MagnetPlan& plan);

// Coils a law energises for one magnet at estimate phi_m (bit i = coil i).
// eq11 / eq12 act on the target coil (the paper's single-coil tests); eq13 on every coil of the sequence
// within one pitch of the magnet (farther coils exert no useful force: the paper's Fig. 13b fifth coil).
uint32_t law_eq11(const MagnetPlan& plan, int32_t phi_m_e4);
uint32_t law_eq12(const MagnetPlan& plan, int32_t phi_m_e4, int32_t dead_band_e4);
uint32_t law_eq13(const MagnetPlan& plan, int32_t phi_m_e4, int32_t dead_band_e4);

// Stepping (Section 6): each coil of the sequence powered for dwell_us, coil by coil; the last one then stays
// on (holding), as the prototype ends with its target coil energised (and as sim_backend's kernel does).
// Advances plan.step_index / plan.done as time passes.
uint32_t law_stepping(MagnetPlan& plan, uint32_t now_us, uint32_t dwell_us);

// The project's improved law (sim_backend/physics/laws.py ImprovedLaw, steps 1-4), on the estimated position
// and velocity: e = target - phi (shortest way), u = sign(e); drive towards the target (sigma = u) while the
// magnet moves away from it or is below the braking curve v^2 < 2 a_b |e|, else brake (sigma = -u); the force
// of sign sigma comes from the two nearest coils beyond w in direction sigma (pulled magnet) or in direction
// -sigma (pushed magnet); within 1 mm and 0.05 m/s of the target it holds with the target coil (its two
// neighbours for a pushed magnet) until it is 4 mm off again.
uint32_t law_improved(MagnetPlan& plan, int32_t phi_m_e4, int32_t v_mdeg_s, const ImprovedTuning& k);

// The coils that hold a magnet at coil `coil` (the coil itself if attracted, its two neighbours if pushed).
uint32_t hold_mask(bool attract, uint8_t coil);

inline uint32_t coil_bit(uint8_t coil) { return bit32(coil % kCoils); }

}  // namespace fw
}  // namespace emass

#endif  // EMASS_FW_LAWS_H

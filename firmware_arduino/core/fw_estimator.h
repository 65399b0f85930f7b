// Two-magnet position estimator fed with debounced gate edges.
//
// A fixed-point port of sim_backend/estimator.py (GateEstimator), so that the simulated coil driver and the
// firmware estimate alike; the reasoning is documented there and in docs/DESIGN.md. In short: a 30 mm magnet
// covers 8.594 degrees, less than the 11.25 degrees between gates, so it blocks at most one gate and a magnet
// between two gates is within +-1.33 degrees of that slot's coil centre. A gate going blocked puts the magnet's
// centre half a body before the gate; a gate clearing puts it half a body past it, on the side decided from the
// entry speed and the time the beam stayed blocked. Between edges the estimate is dead-reckoned with a decaying
// speed and clamped to what the gates allow. A blocked gate no magnet can have reached marks a magnet lost.
//
// Two refinements over estimator.py, both found by closing the loop in tests/firmware/test_closed_loop.cpp:
//  * the pass/reversal guess at a clear stays revisable: the other side of the gate is kept as an alternative,
//    and a next block that only the alternative explains (the neighbouring gate on that side) adopts it
//    instead of declaring the magnet lost;
//  * the entry speed at a block is taken over the slot just crossed (clear of the neighbouring gate to this
//    block: 11.25 - 8.59 = 2.66 degrees) when that is what happened; estimator.py's block-to-block pitch
//    speed is kept only for two blocks in the same direction without a clear of another gate between;
//  * the pass/reversal decision also uses what the firmware knows and estimator.py does not: which coils were
//    on while the magnet was in the beam (set_drive). A magnet driven along its entry direction passes; one
//    coasting or braked passes only if entry_speed * T lies in [0.7 L, 2 L] (a decelerating pass covers L in
//    T with L <= v T <= 2 L); a re-entry of unknown speed against a braking coil is taken as a reversal.
//
// Motion model (set_model): between edges the estimate is predicted with eq. 3 of the paper from the firmware's
// own coil outputs, as estimator.py does with its PhysicsMotionModel (which is what the improved law was
// validated with): the pull or push f(z) of every energised coil within reach, the magnets' repulsion,
// Coulomb friction (static and sliding, with the centripetal normal force) and damping, from tables generated
// from the physics model (fw_force_tables.h, gen_force_tables.py). Dead reckoning with a decaying speed
// leaves the speed far behind a driven magnet's (an accelerating magnet is faster than any past transit
// says), so the switching-curve law brakes late and ends in a +-7 degree limit cycle; with the model the
// estimate follows the drive. With the model, a clear is a pass or a reversal by which side of the beam the
// model has the magnet on (estimator.py), and a block takes the model's speed when it points the right way.
//
// Units: angles e4 (1e-4 degree, fw_geometry.h), velocities mdeg/s, times us. Prediction runs in steps of at
// most 1 ms with precomputed multiply-shift constants: no division in the periodic path.
#ifndef EMASS_FW_ESTIMATOR_H
#define EMASS_FW_ESTIMATOR_H

#include <stdint.h>

#include "emass_messages.h"
#include "fw_geometry.h"

namespace emass {
namespace fw {

struct MagnetEstimate {
  int32_t angle_e4;
  int32_t velocity_mdeg_s;
  bool valid;
  bool lost;
  int8_t in_gate;  // gate currently blocked by this magnet, -1 if none
  int8_t entry_dir;
  int8_t last_block_gate;  // -1 if none yet
  int8_t last_clear_gate;  // gate this magnet cleared last, -1 if it blocked one since
  int8_t last_clear_dir;   // the side it left that gate to (+1 / -1)
  bool alt_valid;          // the other side of the last cleared gate is still possible
  int32_t alt_angle_e4;    // centre on that other side
  uint32_t last_clear_time_us;
  bool entry_known;        // entry speed measured from the slot or pitch just crossed (not a guess)
  int32_t drive_us;        // while in a beam: time the coils pushed it along (+) / against (-) its entry
  uint32_t entry_time_us;
  int32_t entry_speed_mdeg_s;
  uint32_t last_block_time_us;
  uint32_t last_update_us;
};

struct EstimatorStats {
  uint16_t edges;
  uint16_t passes;
  uint16_t reversals;
  uint16_t corrected;  // a pass/reversal guess the next edge proved wrong (and corrected)
  uint16_t inconsistent;
};

class Estimator {
 public:
  // Tuning, as EstimatorConfig in sim_backend/estimator.py.
  static const uint32_t kVelocityDecayUs = 150000;  // speed decay time constant between edges
  static const int32_t kRestSpeedMdegS = 2000;      // below it the estimate relaxes to the coil centre
  static const uint32_t kRestRelaxUs = 200000;
  static const int32_t kMaxSpeedMdegS = 2000000;    // 2000 deg/s (7 m/s): the physics model reaches ~1100

  Estimator() { reset(0, kTurn / 2, 0); }

  // Both estimates valid, at rest, not lost (park positions at start, SET_ESTIMATE).
  void reset(int32_t angle1_e4, int32_t angle2_e4, uint32_t now_us);

  // Dead-reckons both magnets to now_us (no-op for a time not after the last update).
  void predict(uint32_t now_us) {
    predict_one(0, now_us);
    predict_one(1, now_us);
  }
  // The same for one magnet (the firmware spreads the two over two main-loop passes).
  void predict_one(uint8_t magnet, uint32_t now_us);

  // The coil outputs now and which magnets a positive current attracts (bit m); used while a magnet is in a
  // beam to tell a pass from a reversal. Call on every change of the outputs.
  // `negative` (H-bridge builds): the energised coils carrying a negative current; the motion model gives
  // each coil's force the sign polarity x current (a positive coil pulls magnet 1 and pushes magnet 2).
  void set_drive(uint32_t energised, uint8_t attracted, uint32_t negative = 0);

  // Predict with the motion model (true) or by dead reckoning (false, the default); coil_current_ma is the
  // current a switched-on coil carries (I_MAX_A: this board's switches are on or off).
  void set_model(bool on, int16_t coil_current_ma);
  bool model() const { return model_; }

  // Overwrites magnet i's estimate with a true position (ideal sensing on the simulated board).
  void set_truth(uint8_t i, int32_t angle_e4, int32_t velocity_mdeg_s, uint32_t now_us);
  // Feeds one debounced edge. Returns the index (0/1) of a magnet this edge marked lost, else -1.
  int8_t on_edge(uint8_t gate, bool blocked, uint32_t time_us);

  const MagnetEstimate& magnet(uint8_t i) const { return m_[i]; }
  const EstimatorStats& stats() const { return stats_; }
  // MAGNET_STATE.flags: bit0/1 valid, bit2/3 lost.
  uint8_t flags() const;
  bool usable(uint8_t i) const { return m_[i].valid && !m_[i].lost; }

 private:
  void step(MagnetEstimate& m, uint32_t dt);
  void step_model(uint8_t i, uint8_t n_ms);
  // Model: velocity change of magnet i in one 1 ms step from the coils and the other magnet (mdeg/s), at
  // angle_e4; *friction_out the Coulomb limit for speed v (mdeg/s per step).
  int32_t model_accel(uint8_t i, int32_t angle_e4, int32_t v, int32_t* friction_out) const;
  int8_t on_blocked(uint8_t gate, uint32_t t);
  void on_cleared(uint8_t gate, uint32_t t);
  int8_t inconsistent(uint8_t gate);

  int8_t drive_sign(uint8_t i) const;

  MagnetEstimate m_[kMagnets];
  EstimatorStats stats_;
  uint32_t drive_coils_ = 0;
  uint8_t attracted_ = 1;
  // the energised coils as a list for the model (at most kMaxModelCoils; MAX_COILS_ON is 4 by default and
  // farther coils than the first eight in index order are ignored by the model, not by the outputs)
  static const uint8_t kMaxModelCoils = 8;
  uint8_t drive_list_[kMaxModelCoils];
  int32_t drive_angle_[kMaxModelCoils];
  uint8_t drive_negative_;  // bit k: drive_list_[k] carries a negative current
  uint8_t drive_n_ = 0;
  bool model_ = false;
  int32_t coil_q12_ = 0;          // coil_current_ma * 4096 / (1000 * kCoilScale)
  uint32_t clamped_since_us_[kMagnets];
  bool clamped_[kMagnets];
};

}  // namespace fw
}  // namespace emass

#endif  // EMASS_FW_ESTIMATOR_H

// The coil driver: protocol command handling, device state, scenarios, safety and the device streams.
//
// Everything here is portable (no heap, no STL, <stdint.h>): the Arduino layer feeds it bytes, gate samples,
// accelerometer samples and the time, and calls poll() from its main loop. The work of one poll() is bounded
// (at most one "job": the 1 ms control tick, one gate edge, one reply, one tilt step or one stream frame), so
// the main loop's worst case stays far below the 4,000-cycle budget whatever arrives.
//
// Safety rules implemented here (docs/DESIGN.md "Safety"):
//  * every path that ends control (DISARM, ESTOP, STOP_SCENARIO, CLEAR_FAULTS, any fault) switches every coil
//    off first, then reports;
//  * a coil is on only while ARMED/RUNNING, and only within its on-time, duty and the coils-at-once limit;
//  * no host frame for WATCHDOG_TIMEOUT_S while armed: FAULT WATCHDOG, coils off, latched;
//  * invalid commands are NACKed with a reason and change nothing.
#ifndef EMASS_FW_DEVICE_H
#define EMASS_FW_DEVICE_H

#include <stdint.h>

#include "emass_frame.h"
#include "emass_messages.h"
#include "fw_coil_guard.h"
#include "fw_estimator.h"
#include "fw_gates.h"
#include "fw_geometry.h"
#include "fw_hal.h"
#include "fw_laws.h"
#include "fw_params.h"
#include "fw_tilt.h"

namespace emass {
namespace fw {

const uint8_t kFwMajor = 0;
const uint8_t kFwMinor = 1;
const uint8_t kFwPatch = 0;

struct DeviceConfig {
  uint16_t capabilities;   // Capability bits (IMU is set/cleared by set_imu_present)
  uint8_t board;           // Board id for HELLO_REPLY
  uint8_t build_hash[8];   // first 8 bytes of the firmware's git commit
  uint8_t reset_cause;     // FAULT RESET detail (ResetCause bits)
  uint32_t gate_levels;    // gate levels at start (bit g = gate g blocked)
};

// Parses up to 16 hex digits into 8 bytes (the git hash given with -DEMASS_BUILD_HASH); missing digits are 0.
void parse_build_hash(const char* hex, uint8_t out[8]);

class Device {
 public:
  static const uint32_t kTickUs = 1000;        // control and safety tick
  static const uint32_t kHeartbeatUs = 200000; // device HEARTBEAT at 5 Hz (SPEC section 4)
  // Periodic and bulk frames are queued only while at most this many bytes wait in the transmit buffer, so
  // that an urgent frame (ACK/NACK, FAULT, GATE_EVENT) queues behind at most one such frame and ~0.5 ms of
  // bytes at 115200 baud (with 12 bytes, gate edge to GATE_EVENT reached 3.07 ms: make bench-firmware).
  static const uint16_t kQuietBytes = 6;
  // A command's data (HELLO_REPLY, PARAM_VALUE, the SCENARIO_STATUS of a start) waits only for its own ACK
  // to be nearly out: it answers the host, which is waiting for it.
  static const uint16_t kPostQuietBytes = 12;
  // The coil record's buffer (SPEC 3.2.1): records of up to kMaxPayload bytes that wait for the link, the
  // longest a record waits for more changes while the link is quiet, and the payload bytes framed per pass
  // (a 96-byte frame is ~4,800 AVR cycles in one piece).
  static const uint8_t kRecordSlots = 7;
  static const uint32_t kRecordAgeUs = 20000;
  static const uint8_t kRecordStepBytes = 32;

  explicit Device(Hal& hal);

  // Coils off, parameters at their defaults, estimates at the park angles, FAULT RESET sent on the USB link.
  void begin(const DeviceConfig& config, uint32_t now_us);

  // One received byte from `link`. Returns true when it completed a frame (valid or NACKed): the caller
  // stops feeding bytes for this loop iteration so that at most one command is executed per iteration.
  // A completed command frame is executed by the next poll() job, not here (a command and its reply's
  // encoding are a job of their own: the main-loop budget); a byte arriving on a link whose frame still
  // waits executes that frame first. A host heartbeat is handled at once (it only feeds the watchdog).
  bool on_byte(uint8_t link, uint8_t byte, uint32_t now_us);
  // False while a received frame on `link` waits for its poll() job: the main loop reads no more of its bytes.
  bool rx_ready(uint8_t link) const { return !(rx_pending_ & (1u << link)); }

  // A raw sample of all gates (bit g = gate g blocked) taken at time_us; only changes need to be fed.
  void on_gate_sample(uint32_t blocked, uint32_t time_us) { gates_.sample(blocked, time_us); }

  // Accelerometer sample (MPU-6050 raw counts) and IMU availability.
  void on_accel(int16_t ax, int16_t ay, int16_t az, uint32_t time_us) { tilt_.feed(ax, ay, az, time_us); }
  void set_imu_present(bool present);
  // The IMU stopped answering: FAULT IMU (informational), capability cleared.
  void on_imu_failed(uint32_t now_us);

  // Runs at most one job; call as often as possible. With light = true only the cheap checks (the heartbeat
  // watchdog) run: the main loop passes it on the passes that read the links, the gates and the IMU.
  void poll(uint32_t now_us, bool light = false);
  // The jobs of poll(), one per call; the values are what emass_loop_worst_job reports (DESIGN.md).
  enum Job : uint8_t {
    kJobChecks = 1,          // the cheap checks only (an input pass, or nothing to do)
    kJobFlush = 2,           // the frame built in the previous pass out to the UART
    kJobTick = 3,            // the 1 ms safety tick
    kJobPlan = 4,            // a magnet's scenario plan
    kJobOutputs = 5,         // the coil outputs the control tick decided
    kJobGateEvent = 6,       // a debounced gate edge into a GATE_EVENT
    kJobCommand = 7,         // a received command executed, its reply built
    kJobEstimatorEdge = 8,   // the estimator takes the gate edge
    kJobPlanWays = 9,        // both magnets' ways round, before their plans
    kJobDrive = 10,          // the estimator's motion model takes the new outputs
    kJobPredict1 = 11,       // the control tick's passes: predict magnet 1, magnet 2,
    kJobPredict2 = 12,
    kJobLaw1 = 13,           //   magnet 1's law, magnet 2's law,
    kJobLaw2 = 14,
    kJobSettle = 15,         //   the settle check and the supply limit
    kJobTilt = 20,           // one step of the tilt computation
    kJobPost = 21,           // the data a command produced (HELLO_REPLY, status, parameters)
    kJobStream = 30,         // one periodic stream frame
    kJobRecordFrame = 31,    // the coil record framed
    kJobRecordChanges = 32,  // the output changes into the coil record
    kJobGuard = 33,          // the coil guard takes the new outputs
  };
  // Which job the last poll() ran, for the loop's worst-pass diagnostics (emass_fw.ino).
  uint8_t last_job() const { return last_job_; }

  // ---- state, for the Arduino layer and the tests
  uint8_t state() const { return state_; }
  uint16_t faults() const { return faults_; }
  uint32_t energised() const { return energised_; }
  int16_t current_ma(uint8_t coil) const { return current_ma_[coil % kCoils]; }
  const Params& params() const { return params_; }
  const Estimator& estimator() const { return est_; }
  const CoilGuard& guard() const { return guard_; }
  uint16_t capabilities() const { return caps_; }
  uint16_t tx_dropped() const { return tx_dropped_; }
  // coil record: output changes so far (the next one's index) and the ones it could not record
  uint16_t record_changes_count() const { return static_cast<uint16_t>(rec_index_ + 1); }
  uint16_t record_lost() const { return rec_lost_; }
  uint8_t scenario_state() const { return sc_state_; }
  uint8_t scenario_result() const { return sc_result_; }
  const MagnetPlan& plan(uint8_t magnet) const { return plan_[magnet % kMagnets]; }
  uint8_t scenario_law() const { return sc_law_; }
  // The last FAULT this device raised (code 0: none since begin) and its detail (the coil, the magnet).
  uint8_t last_fault_code() const { return last_fault_code_; }
  uint8_t last_fault_detail() const { return last_fault_detail_; }

  // ---- ideal sensing (RUN_SCENARIO flags bit0; only a board with the SIMULATED capability accepts it):
  // the scenario's law runs on the true positions that the simulated board hands in with set_truth.
  bool ideal_run() const { return ideal_ && running_; }
  // Every scenario runs with ideal sensing (the simulated board's ideal_sensing option).
  void force_ideal_sensing(bool on) { force_ideal_ = on; }
  void set_truth(const int32_t angle_e4[2], const int32_t velocity_mdeg_s[2], uint32_t now_us);

 private:
  uint8_t last_job_ = 0;
  bool ideal_ = false;
  bool drive_due_ = false;  // the outputs changed: the estimator's set_drive is the next job
  bool guard_due_ = false;  // and then the coil guard's set_energised
  bool force_ideal_ = false;
  uint8_t last_fault_code_ = 0;
  uint8_t last_fault_detail_ = 0;
  bool edge_pending_ = false;  // edge_ was reported (GATE_EVENT) but not yet given to the estimator
  GateEdge edge_ = {};
  uint8_t rx_pending_ = 0;  // bit per link: a completed command frame waits for its poll() job
  uint32_t rx_pending_us_[2] = {0, 0};  // when it was received
  enum Post { kPostNone = 0, kPostHelloReply, kPostParam, kPostScenarioStatus };
  struct Reply {
    uint16_t seq;
    uint8_t type;
    uint8_t error;  // 0 = ACK
  };

  void reset_state(const DeviceConfig& config, uint32_t now);

  // commands
  void handle_frame(uint8_t link, const FrameDecoder& rx, uint32_t now);
  uint8_t execute(uint8_t type, const uint8_t* p, uint8_t len, uint32_t now);
  uint8_t cmd_arm(uint32_t now);
  uint8_t cmd_set_param(const uint8_t* p, uint8_t len);
  uint8_t cmd_get_param(const uint8_t* p, uint8_t len);
  uint8_t cmd_set_coil(const uint8_t* p, uint8_t len, uint32_t now);
  uint8_t cmd_run_scenario(const uint8_t* p, uint8_t len, uint32_t now);
  uint8_t cmd_step_magnet(const uint8_t* p, uint8_t len, uint32_t now);
  uint8_t cmd_set_estimate(const uint8_t* p, uint8_t len, uint32_t now);
  void send_reply(uint16_t seq, uint8_t type, uint8_t error);
  void note_nack(uint8_t error, uint32_t now);

  // scenarios
  uint8_t start_scenario(uint8_t scenario, uint8_t law, const int32_t target_e4[2], const uint8_t* coils1,
                         uint8_t n1, const uint8_t* coils2, uint8_t n2, const bool active[2], uint32_t now);
  void plan_ways();
  void plan_magnet(uint8_t m, uint32_t now);
  void control_tick(uint32_t now);
  void run_law(uint8_t magnet, uint32_t now);
  void end_scenario(uint8_t state, uint8_t result, uint32_t now);
  uint8_t progress_pct() const;

  // coils and safety
  // Drives the outputs (current_ma_ holds the set-points); refuses anything while not armed.
  void set_outputs(uint32_t mask, uint32_t negative, uint32_t now);
  void all_coils_off(uint32_t now);
  // the coil record (SPEC 3.2.1): an output change is queued here, recorded by the next job pass
  void note_coil_change(uint32_t energised, uint32_t negative, uint32_t now);
  void record_changes();
  void record_close();
  bool record_due(uint32_t now) const;
  void record_start_frame(uint32_t now);
  void record_frame_job();
  void record_finish_now();
  uint32_t limit_coils(uint32_t mask) const;
  void raise_fault(uint8_t code, uint8_t detail, uint32_t now);
  void safety_tick(uint32_t now);

  // output
  bool send(uint8_t type, const uint8_t* payload, uint8_t len);
  template <class M>
  bool send_msg(const M& msg) {
    uint8_t payload[kMaxPayload];
    uint8_t n = msg.encode(payload, kMaxPayload);
    return send(M::kType, payload, n);
  }
  // Encodes the message's payload now and leaves the framing (CRC, COBS, the copy to the UART) to the next
  // poll(): a frame costs ~2,000 AVR cycles in all, so building it and sending it are two passes.
  template <class M>
  void queue_msg(const M& msg) {
    flush_outbox();
    out_len_ = msg.encode(out_payload_, kMaxPayload);
    out_type_ = M::kType;
    out_valid_ = true;
  }
  void flush_outbox();
  bool send_heartbeat(uint32_t now);
  bool send_status(uint32_t now);
  bool send_coil_state(uint32_t now);
  bool send_magnet_state(uint32_t now);
  bool send_hello_reply(uint32_t now);
  bool send_param(uint8_t id);
  bool stream_job(uint32_t now);
  bool quiet(uint16_t bytes);  // the transmit buffer holds at most this many bytes

  Hal& hal_;
  Params params_;
  FrameDecoder rx_[kLinks];
  Estimator est_;
  GateDebouncer gates_;
  CoilGuard guard_;
  Tilt tilt_;

  uint8_t state_;
  uint16_t faults_;
  uint16_t caps_;
  uint8_t board_;
  uint8_t build_hash_[8];
  uint8_t link_;  // link of the last valid host frame: replies and streams go there
  uint16_t tx_capacity_[kLinks];  // tx_free() of each link when empty (read at begin)
  uint32_t last_rx_us_;

  Reply replies_[8];
  uint8_t reply_next_;
  uint8_t post_;
  uint32_t post_params_;  // bit id: PARAM_VALUE still to send

  bool out_valid_;
  uint8_t out_type_, out_len_;
  uint8_t out_payload_[kMaxPayload];

  uint16_t tx_seq_;
  uint16_t tx_dropped_;
  uint8_t nack_burst_;
  uint32_t nack_window_us_;

  // coils
  uint32_t energised_;
  uint32_t negative_;
  int16_t current_ma_[kCoils];
  uint32_t max_on_us_[kCoils];
  uint32_t coils_changed_us_;  // when the outputs took their present state
  bool coils_dirty_;           // COIL_STATE has not shown the present state yet

  // the coil record (SPEC 3.2.1): closed records wait in a ring of slots, oldest at rec_head_; the open
  // one (rec_open_) is the slot after them. A record is framed in place in its slot, over job passes.
  struct Change {
    uint32_t time_us;
    uint32_t energised;
    uint32_t negative;
  };
  Change rec_queue_[2];  // changes not yet recorded (at most two happen in one pass: off, then hold)
  uint8_t rec_queued_;
  uint8_t rec_buf_[kRecordSlots][FrameEncoder::kInPlace + kMaxPayload];
  uint8_t rec_len_[kRecordSlots];
  uint8_t rec_head_, rec_ready_;
  bool rec_open_;
  CoilRecordWriter rec_writer_;
  uint32_t rec_open_us_, rec_last_us_;  // the open record's first and last change
  uint16_t rec_index_, rec_lost_, rec_counter_;
  FrameEncoder rec_enc_;
  bool rec_framing_;  // the oldest record is being framed: no other frame goes out before it

  // scenario
  bool running_;
  uint8_t sc_id_, sc_law_, sc_state_, sc_result_;
  MagnetPlan plan_[kMagnets];
  // A scenario's plans are made in the passes after its command (planning costs thousands of cycles):
  struct PlanRequest {
    int32_t target_e4;
    uint8_t n;                     // 0: every coil on the way
    uint8_t coils[kMaxSequence];
    bool active;
    bool table;                    // Section 3.4 set: coils first..last plus the braking coil
    uint8_t first, last;
  };
  PlanRequest req_[kMagnets];
  uint8_t plans_pending_;  // bit m: plan_[m] still to be made from req_[m]; bit 2: ways_ first
  int8_t ways_[kMagnets];  // plan_ways(): each magnet's way round
  uint32_t want_[kMagnets];  // coils each magnet's law asks for in the current control tick
  uint32_t pct_recip_[kMagnets];  // progress_pct(): 100 * 2^16 / (total travel / 64), from the start
  int32_t pct_total64_[kMagnets];
  uint32_t sc_start_us_;
  uint32_t sc_end_us_;
  bool in_tol_;
  uint32_t in_tol_since_us_;
  bool status_dirty_;
  static const uint8_t kFinalStatusRepeats = 2;
  uint8_t final_repeats_;  // copies of the final SCENARIO_STATUS still to send

  // timers and stream counters
  uint32_t last_tick_us_;
  uint8_t control_phase_;
  bool outputs_due_;  // control_tick chose new outputs (next_mask_), applied in the next pass
  uint32_t next_mask_, next_negative_;  // 1, 2: predict magnet 1, 2; 3: laws and outputs; 0: done
  uint32_t last_hb_us_, last_status_us_, last_coil_us_, last_magnet_us_, last_tilt_us_;
  uint16_t gate_counter_, tilt_counter_, coil_counter_, magnet_counter_;
  bool tilt_new_;
  uint8_t stream_rr_;
};

}  // namespace fw
}  // namespace emass

#endif  // EMASS_FW_DEVICE_H

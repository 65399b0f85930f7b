// E-MASS coil-driver protocol v1, message payloads (protocol/SPEC.md section 3).
//
// One POD struct per message, field names as in SPEC.md (snake_case), packed little-endian by explicit byte
// shifts (never a memcpy of a struct). For every struct:
//   static const uint8_t kType;                       // the frame type
//   bool decode(const uint8_t* p, uint8_t len);       // false if len is too short / inconsistent with its
//                                                     // counts; longer payloads are accepted (SPEC section 7)
//   uint8_t encode(uint8_t* out, uint8_t cap) const;  // payload length, 0 if cap is too small or a count
//                                                     // field is out of range
// Enum-valued fields are kept as raw uint8_t: a receiver must be able to hold (and NACK) values it does not
// know. ARM, DISARM, ESTOP, STOP_SCENARIO, TARE_TILT and CLEAR_FAULTS have an empty payload and no struct.
#ifndef EMASS_MESSAGES_H
#define EMASS_MESSAGES_H

#include <stddef.h>
#include <stdint.h>

#include "emass_frame.h"

namespace emass {

// ---------------------------------------------------------------- enums of SPEC section 3

enum DeviceState { kDeviceIdle = 0, kDeviceArmed = 1, kDeviceRunning = 2, kDeviceFault = 3, kDeviceEstop = 4 };

enum ScenarioId {
  kScenarioCustom = 0,
  kScenarioMotor1 = 1,  // malfunction of motor I (Table 2)
  kScenarioMotor2 = 2,
  kScenarioMotor3 = 3,
  kScenarioMotor4 = 4,
  kScenarioNeutral = 5,  // back to PARK_DEG_1 / PARK_DEG_2
};

enum ScenarioState {
  kScenarioIdle = 0,
  kScenarioRunning = 1,
  kScenarioSettled = 2,
  kScenarioAborted = 3,
  kScenarioFailed = 4,
};

enum ScenarioResult {
  kResultNone = 0,
  kResultOk = 1,
  kResultTimeout = 2,
  kResultAborted = 3,
  kResultFault = 4,
  kResultMagnetLost = 5,
};

// NACK.error (SPEC section 3.5)
enum ErrorCode {
  kErrUnknownType = 1,
  kErrBadLength = 2,
  kErrBadState = 3,
  kErrNotArmed = 4,
  kErrBadParam = 5,
  kErrOutOfRange = 6,
  kErrFaultActive = 7,
  kErrNoImu = 8,
  kErrBadLaw = 9,
  kErrLimit = 10,
  kErrBusy = 11,
};

// FAULT.code (SPEC section 3.6); HEARTBEAT.faults has bit (code - 1) set for each latched fault.
enum FaultCode {
  kFaultWatchdog = 1,
  kFaultOverTemperature = 2,
  kFaultSupply = 3,
  kFaultMagnetLost = 4,
  kFaultBadCommand = 5,
  kFaultTiltLimit = 6,
  kFaultCoilOnTime = 7,
  kFaultImu = 8,
  kFaultReset = 9,
};
inline uint16_t fault_bit(uint8_t code) { return (code >= 1 && code <= 16) ? static_cast<uint16_t>(1u << (code - 1)) : 0; }

// FAULT RESET detail bits (reset cause)
enum ResetCause { kResetPowerOn = 1, kResetExternal = 2, kResetBrownOut = 4, kResetWatchdog = 8 };

// Parameter ids (SPEC section 3.4), f32 values
enum ParamId {
  kParamIMaxA = 1,
  kParamDeadBandDeg = 2,
  kParamStepDwellS = 3,
  kParamControlLaw = 4,
  kParamWatchdogTimeoutS = 5,
  kParamCoilDutyLimit = 6,
  kParamCoilMaxOnS = 7,
  kParamMaxCoilsOn = 8,
  kParamGateDebounceUs = 9,
  kParamTiltRateHz = 10,
  kParamMagnetStateRateHz = 11,
  kParamParkDeg1 = 12,
  kParamParkDeg2 = 13,
  kParamSettleTolDeg = 14,
  kParamSettleTimeS = 15,
  kParamStatusRateHz = 16,
  kParamScenarioTimeoutS = 17,
  kParamCoilStateRateHz = 18,
  kParamDutyWindowS = 19,
  kParamTiltLimitDeg = 20,
  kParamHoldCurrentA = 21,
  kParamCount = 21,    // highest defined id
  kParamAll = 0xFF,    // GET_PARAM: every parameter
};

// RUN_SCENARIO.law and parameter CONTROL_LAW
enum ControlLaw {
  kLawDefault = 0,  // RUN_SCENARIO only: use parameter CONTROL_LAW
  kLawStepping = 1,
  kLawImproved = 2,
  kLawEq11 = 11,
  kLawEq12 = 12,
  kLawEq13 = 13,
};

// HELLO_REPLY.capabilities bits
enum Capability {
  kCapImu = 1 << 0,
  kCapBidirectional = 1 << 1,
  kCapSimulated = 1 << 2,
  kCapHwWatchdog = 1 << 3,
  kCapSerial1 = 1 << 4,
};

// HELLO_REPLY.board
enum Board { kBoardUnknown = 0, kBoardMega2560 = 1, kBoardSimulated = 2, kBoardEmulated = 3 };

// MAGNET_STATE.flags
enum MagnetFlags { kMagnet1Valid = 1, kMagnet2Valid = 2, kMagnet1Lost = 4, kMagnet2Lost = 8 };

// TEXT.level
enum TextLevel { kTextDebug = 0, kTextInfo = 1, kTextWarning = 2, kTextError = 3 };

// RUN_SCENARIO.flags
enum RunScenarioFlags { kRunIdealSensing = 1 };

const uint8_t kCoilCount = 32;
const uint8_t kMaxScenarioCoils = 64;  // n1 + n2
const uint8_t kMaxText = kMaxPayload - 1;

// ---------------------------------------------------------------- host -> device

struct Hello {
  static const uint8_t kType = kHello;
  static const uint8_t kLen = 1;
  uint8_t host_protocol;
  bool decode(const uint8_t* p, uint8_t len);
  uint8_t encode(uint8_t* out, uint8_t cap) const;
};

// HEARTBEAT, host -> device layout
struct HostHeartbeat {
  static const uint8_t kType = kHeartbeat;
  static const uint8_t kLen = 4;
  uint32_t host_time_ms;
  bool decode(const uint8_t* p, uint8_t len);
  uint8_t encode(uint8_t* out, uint8_t cap) const;
};

struct SetParam {
  static const uint8_t kType = kSetParam;
  static const uint8_t kLen = 5;
  uint8_t param;  // ParamId
  float value;
  bool decode(const uint8_t* p, uint8_t len);
  uint8_t encode(uint8_t* out, uint8_t cap) const;
};

struct GetParam {
  static const uint8_t kType = kGetParam;
  static const uint8_t kLen = 1;
  uint8_t param;  // ParamId or kParamAll
  bool decode(const uint8_t* p, uint8_t len);
  uint8_t encode(uint8_t* out, uint8_t cap) const;
};

struct SetCoil {
  static const uint8_t kType = kSetCoil;
  static const uint8_t kLen = 5;
  uint8_t coil;        // 0-based index (paper coil k = index k - 1)
  int16_t current_ma;  // signed set-point; 0 = off
  uint16_t max_on_ms;  // 0 = COIL_MAX_ON_S
  bool decode(const uint8_t* p, uint8_t len);
  uint8_t encode(uint8_t* out, uint8_t cap) const;
};

// RUN_SCENARIO (SPEC section 3.3). The two coil lists share one array to save RAM on the device:
// coils[0..n1) is coils1 and coils[n1..n1+n2) is coils2.
struct RunScenario {
  static const uint8_t kType = kRunScenario;
  static const uint8_t kLen = 9;  // fixed part
  uint8_t scenario;  // ScenarioId
  uint8_t law;       // ControlLaw
  uint8_t flags;     // RunScenarioFlags
  uint16_t target1_cdeg;
  uint16_t target2_cdeg;
  uint8_t n1;
  uint8_t n2;
  uint8_t coils[kMaxScenarioCoils];
  const uint8_t* coils1() const { return coils; }
  const uint8_t* coils2() const { return coils + n1; }
  // decode: false if len < 9 + n1 + n2 or n1 + n2 > 64. encode: 0 if n1 + n2 > 64.
  bool decode(const uint8_t* p, uint8_t len);
  uint8_t encode(uint8_t* out, uint8_t cap) const;
};

struct StepMagnet {
  static const uint8_t kType = kStepMagnet;
  static const uint8_t kLen = 2;
  uint8_t magnet;  // 0 or 1
  int8_t steps;
  bool decode(const uint8_t* p, uint8_t len);
  uint8_t encode(uint8_t* out, uint8_t cap) const;
};

struct SetEstimate {
  static const uint8_t kType = kSetEstimate;
  static const uint8_t kLen = 4;
  uint16_t angle1_cdeg;
  uint16_t angle2_cdeg;
  bool decode(const uint8_t* p, uint8_t len);
  uint8_t encode(uint8_t* out, uint8_t cap) const;
};

// ---------------------------------------------------------------- device -> host

// HEARTBEAT, device -> host layout
struct DeviceHeartbeat {
  static const uint8_t kType = kHeartbeat;
  static const uint8_t kLen = 13;
  uint32_t device_time_us;
  uint8_t state;     // DeviceState
  uint16_t faults;   // bit (code - 1) per latched FaultCode
  uint16_t rx_frames;
  uint16_t rx_errors;
  uint16_t tx_dropped;
  bool decode(const uint8_t* p, uint8_t len);
  uint8_t encode(uint8_t* out, uint8_t cap) const;
};

struct HelloReply {
  static const uint8_t kType = kHelloReply;
  static const uint8_t kLen = 23;
  uint8_t protocol;
  uint8_t protocol_minor;
  uint8_t fw_major;
  uint8_t fw_minor;
  uint8_t fw_patch;
  uint8_t build_hash[8];  // first 8 bytes of the git commit, raw
  uint8_t board;          // Board
  uint8_t coil_count;
  uint8_t gate_count;
  uint16_t capabilities;  // Capability bits
  uint32_t device_time_us;
  uint8_t max_payload;
  bool decode(const uint8_t* p, uint8_t len);
  uint8_t encode(uint8_t* out, uint8_t cap) const;
};

struct Ack {
  static const uint8_t kType = kAck;
  static const uint8_t kLen = 3;
  uint16_t acked_seq;
  uint8_t acked_type;
  bool decode(const uint8_t* p, uint8_t len);
  uint8_t encode(uint8_t* out, uint8_t cap) const;
};

struct Nack {
  static const uint8_t kType = kNack;
  static const uint8_t kLen = 4;
  uint16_t acked_seq;
  uint8_t acked_type;
  uint8_t error;  // ErrorCode
  bool decode(const uint8_t* p, uint8_t len);
  uint8_t encode(uint8_t* out, uint8_t cap) const;
};

struct ParamValue {
  static const uint8_t kType = kParamValue;
  static const uint8_t kLen = 5;
  uint8_t param;  // ParamId
  float value;
  bool decode(const uint8_t* p, uint8_t len);
  uint8_t encode(uint8_t* out, uint8_t cap) const;
};

struct ScenarioStatus {
  static const uint8_t kType = kScenarioStatus;
  static const uint8_t kLen = 17;
  uint32_t device_time_us;
  uint8_t scenario;  // ScenarioId
  uint8_t law;       // ControlLaw
  uint8_t state;     // ScenarioState
  uint8_t result;    // ScenarioResult
  uint8_t progress_pct;
  uint32_t elapsed_us;
  uint16_t angle1_cdeg;
  uint16_t angle2_cdeg;
  bool decode(const uint8_t* p, uint8_t len);
  uint8_t encode(uint8_t* out, uint8_t cap) const;
};

struct GateEvent {
  static const uint8_t kType = kGateEvent;
  static const uint8_t kLen = 8;
  uint16_t counter;
  uint32_t device_time_us;
  uint8_t gate;     // 0-based gate index
  uint8_t blocked;  // 1 blocked, 0 cleared
  bool decode(const uint8_t* p, uint8_t len);
  uint8_t encode(uint8_t* out, uint8_t cap) const;
};

struct TiltSample {
  static const uint8_t kType = kTiltSample;
  static const uint8_t kLen = 10;
  uint16_t counter;
  uint32_t device_time_us;
  int16_t roll_cdeg;
  int16_t pitch_cdeg;
  bool decode(const uint8_t* p, uint8_t len);
  uint8_t encode(uint8_t* out, uint8_t cap) const;
};

// COIL_STATE: current_ma[j] is the set-point of the j-th set bit of `energised` (ascending coil index);
// count() == popcount(energised) entries are used.
struct CoilState {
  static const uint8_t kType = kCoilState;
  static const uint8_t kLen = 10;  // fixed part
  uint16_t counter;
  uint32_t device_time_us;
  uint32_t energised;  // bit i = coil index i
  int16_t current_ma[kCoilCount];
  uint8_t count() const;
  // Set-point of coil index `coil` (0 if it is not energised).
  int16_t current_of(uint8_t coil) const;
  bool decode(const uint8_t* p, uint8_t len);
  uint8_t encode(uint8_t* out, uint8_t cap) const;
};

struct MagnetState {
  static const uint8_t kType = kMagnetState;
  static const uint8_t kLen = 15;
  uint16_t counter;
  uint32_t device_time_us;
  uint16_t angle1_cdeg;
  int16_t velocity1_ddeg_s;
  uint16_t angle2_cdeg;
  int16_t velocity2_ddeg_s;
  uint8_t flags;  // MagnetFlags
  bool decode(const uint8_t* p, uint8_t len);
  uint8_t encode(uint8_t* out, uint8_t cap) const;
};

struct Fault {
  static const uint8_t kType = kFault;
  static const uint8_t kLen = 6;
  uint32_t device_time_us;
  uint8_t code;  // FaultCode
  uint8_t detail;
  bool decode(const uint8_t* p, uint8_t len);
  uint8_t encode(uint8_t* out, uint8_t cap) const;
};

// TEXT: UTF-8, not NUL-terminated, text_len <= 95 bytes.
struct Text {
  static const uint8_t kType = kText;
  static const uint8_t kLen = 1;  // fixed part
  uint8_t level;
  uint8_t text_len;
  char text[kMaxText];
  // Copies a NUL-terminated string, truncated to 95 bytes (possibly inside a UTF-8 sequence: callers that
  // send non-ASCII text keep it short).
  void set(uint8_t level_, const char* s);
  bool decode(const uint8_t* p, uint8_t len);
  uint8_t encode(uint8_t* out, uint8_t cap) const;
};

// ---------------------------------------------------------------- COIL_RECORD (SPEC section 3.2.1)
//
// Every change of the coil outputs, batched: the state that began at t0_us, then entries each dt_us after the
// previous one. An entry names a recent state by reference or carries it as a literal; the writer chooses
// exactly as the SPEC's canonical encoding (and the Python encoder) does, so both produce the same bytes.

const uint8_t kCoilRecordFixed = 13;       // counter, index, lost, t0_us, level_ma, n
const uint8_t kCoilRecordMru = 6;          // states an entry can refer to (the current one and five before)
const uint16_t kCoilRecordDtEscape = 0x1FFF;  // token dt value: the time step follows as a u32

// One state of the coil outputs as the writer takes it. current_ma: the set-point magnitude (mA) of every
// coil, indexed by coil (32 entries; only energised coils are read), or 0 when every energised coil carries
// the record's level_ma.
struct CoilOutputs {
  uint32_t energised;
  uint32_t negative;       // reversed coils (H-bridge), a subset of energised
  const int16_t* current_ma;
};

class CoilRecordWriter {
 public:
  // Starts a record in out[0 .. cap) (cap <= kMaxPayload) with the base state that began at t0_us (the
  // index-th output change since reset); false if even that does not fit.
  bool begin(uint8_t* out, uint8_t cap, uint16_t counter, uint16_t index, uint16_t lost, uint32_t t0_us,
             uint16_t level_ma, const CoilOutputs& base);
  // Appends the state the outputs took dt_us after the previous one. False, and nothing written, if it does
  // not fit in cap or the record has 255 entries. The payload is complete after every call.
  bool add(uint32_t dt_us, const CoilOutputs& s);
  uint8_t length() const { return len_; }
  uint8_t entries() const { return out_ ? out_[12] : 0; }

 private:
  struct Recent {
    uint32_t energised;
    uint32_t negative;
    uint8_t custom;  // its currents differ from level_: never referred to
  };
  bool custom(const CoilOutputs& s) const;
  // Writes the state's bytes at dst (at most room bytes); returns their number, 0 if they do not fit.
  uint8_t put_state(const CoilOutputs& s, bool custom, uint8_t* dst, uint8_t room) const;
  void remember(const CoilOutputs& s, bool custom);

  uint8_t* out_ = 0;
  uint8_t cap_ = 0;
  uint8_t len_ = 0;
  uint16_t level_ = 0;
  uint8_t recent_n_ = 0;
  uint8_t order_[kCoilRecordMru];  // recent_ slots, most recent first (moving a byte, not a state)
  Recent recent_[kCoilRecordMru];
};

// One output change read from a record. currents: the u16 set-point magnitudes (little-endian, one per
// energised coil in ascending index) inside the payload, or 0 when every energised coil carries level_ma.
struct CoilRecordTransition {
  uint16_t index;
  uint32_t time_us;
  uint32_t energised;
  uint32_t negative;
  const uint8_t* currents;
  uint16_t level_ma;
  // Signed set-point of coil `coil` (0 if it is not energised), as COIL_STATE reports it.
  int16_t current_of(uint8_t coil) const;
};

class CoilRecordReader {
 public:
  // Checks the whole payload against SPEC section 3.2.1 (the bad_length rules of section 2.1) and reads the
  // header; false if it is not a complete record. Trailing bytes after the n entries are ignored.
  bool begin(const uint8_t* p, uint8_t len);
  // The base state, then every entry in order; false after the last.
  bool next(CoilRecordTransition* out);

  uint16_t counter;
  uint16_t index;
  uint16_t lost;
  uint32_t t0_us;
  uint16_t level_ma;
  uint8_t n;  // entries after the base state

 private:
  struct State {
    uint32_t energised;
    uint32_t negative;
    const uint8_t* currents;
  };
  // Parses the state at pos_ (a literal of `form`: 5 one run, 6 two runs, 7 a STATE); false if malformed.
  bool read_state(uint8_t form, State* s);
  bool walk(bool resolve, CoilRecordTransition* out);

  const uint8_t* p_;
  uint8_t len_;
  uint8_t pos_;
  uint8_t done_;  // entries read so far (0: the base is next)
  bool base_read_;
  uint32_t time_;
  uint8_t recent_n_;
  State recent_[kCoilRecordMru];
};

// Encodes a message struct as a complete frame (payload via a stack buffer of kMaxPayload bytes).
// Returns the wire length, 0 if the message does not encode or out_cap is too small.
template <class M>
size_t encode_message(const M& msg, uint16_t seq, uint8_t* out, size_t out_cap) {
  uint8_t payload[kMaxPayload];
  uint8_t n = msg.encode(payload, kMaxPayload);
  if (n == 0 && M::kLen != 0) return 0;
  return encode_frame(M::kType, seq, payload, n, out, out_cap);
}

}  // namespace emass

#endif  // EMASS_MESSAGES_H

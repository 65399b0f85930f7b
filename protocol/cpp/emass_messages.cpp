// Message payload packing (SPEC section 3). Offsets are written out per field so that each function reads
// like the SPEC table it implements.
#include "emass_messages.h"

#include <string.h>

#include "emass_bytes.h"

namespace emass {

// Out-of-class definitions: C++11 needs them when a constant is odr-used (bound to a const reference).
#define EMASS_DEFINE_CONSTANTS(M) \
  const uint8_t M::kType;         \
  const uint8_t M::kLen;
EMASS_DEFINE_CONSTANTS(Hello)
EMASS_DEFINE_CONSTANTS(HostHeartbeat)
EMASS_DEFINE_CONSTANTS(SetParam)
EMASS_DEFINE_CONSTANTS(GetParam)
EMASS_DEFINE_CONSTANTS(SetCoil)
EMASS_DEFINE_CONSTANTS(RunScenario)
EMASS_DEFINE_CONSTANTS(StepMagnet)
EMASS_DEFINE_CONSTANTS(SetEstimate)
EMASS_DEFINE_CONSTANTS(DeviceHeartbeat)
EMASS_DEFINE_CONSTANTS(HelloReply)
EMASS_DEFINE_CONSTANTS(Ack)
EMASS_DEFINE_CONSTANTS(Nack)
EMASS_DEFINE_CONSTANTS(ParamValue)
EMASS_DEFINE_CONSTANTS(ScenarioStatus)
EMASS_DEFINE_CONSTANTS(GateEvent)
EMASS_DEFINE_CONSTANTS(TiltSample)
EMASS_DEFINE_CONSTANTS(CoilState)
EMASS_DEFINE_CONSTANTS(MagnetState)
EMASS_DEFINE_CONSTANTS(Fault)
EMASS_DEFINE_CONSTANTS(Text)
#undef EMASS_DEFINE_CONSTANTS

// ---------------------------------------------------------------- host -> device

bool Hello::decode(const uint8_t* p, uint8_t len) {
  if (len < kLen) return false;
  host_protocol = p[0];
  return true;
}
uint8_t Hello::encode(uint8_t* out, uint8_t cap) const {
  if (cap < kLen) return 0;
  out[0] = host_protocol;
  return kLen;
}

bool HostHeartbeat::decode(const uint8_t* p, uint8_t len) {
  if (len < kLen) return false;
  host_time_ms = get_u32(p);
  return true;
}
uint8_t HostHeartbeat::encode(uint8_t* out, uint8_t cap) const {
  if (cap < kLen) return 0;
  put_u32(out, host_time_ms);
  return kLen;
}

bool SetParam::decode(const uint8_t* p, uint8_t len) {
  if (len < kLen) return false;
  param = p[0];
  value = get_f32(p + 1);
  return true;
}
uint8_t SetParam::encode(uint8_t* out, uint8_t cap) const {
  if (cap < kLen) return 0;
  out[0] = param;
  put_f32(out + 1, value);
  return kLen;
}

bool GetParam::decode(const uint8_t* p, uint8_t len) {
  if (len < kLen) return false;
  param = p[0];
  return true;
}
uint8_t GetParam::encode(uint8_t* out, uint8_t cap) const {
  if (cap < kLen) return 0;
  out[0] = param;
  return kLen;
}

bool SetCoil::decode(const uint8_t* p, uint8_t len) {
  if (len < kLen) return false;
  coil = p[0];
  current_ma = get_i16(p + 1);
  max_on_ms = get_u16(p + 3);
  return true;
}
uint8_t SetCoil::encode(uint8_t* out, uint8_t cap) const {
  if (cap < kLen) return 0;
  out[0] = coil;
  put_i16(out + 1, current_ma);
  put_u16(out + 3, max_on_ms);
  return kLen;
}

bool RunScenario::decode(const uint8_t* p, uint8_t len) {
  if (len < kLen) return false;
  const uint16_t total = static_cast<uint16_t>(p[7]) + p[8];
  if (total > kMaxScenarioCoils || len < kLen + total) return false;
  scenario = p[0];
  law = p[1];
  flags = p[2];
  target1_cdeg = get_u16(p + 3);
  target2_cdeg = get_u16(p + 5);
  n1 = p[7];
  n2 = p[8];
  memcpy(coils, p + kLen, total);  // coils1 then coils2, as on the wire
  return true;
}
uint8_t RunScenario::encode(uint8_t* out, uint8_t cap) const {
  const uint16_t total = static_cast<uint16_t>(n1) + n2;
  if (total > kMaxScenarioCoils || cap < kLen + total) return 0;
  out[0] = scenario;
  out[1] = law;
  out[2] = flags;
  put_u16(out + 3, target1_cdeg);
  put_u16(out + 5, target2_cdeg);
  out[7] = n1;
  out[8] = n2;
  memcpy(out + kLen, coils, total);
  return static_cast<uint8_t>(kLen + total);
}

bool StepMagnet::decode(const uint8_t* p, uint8_t len) {
  if (len < kLen) return false;
  magnet = p[0];
  steps = static_cast<int8_t>(p[1]);
  return true;
}
uint8_t StepMagnet::encode(uint8_t* out, uint8_t cap) const {
  if (cap < kLen) return 0;
  out[0] = magnet;
  out[1] = static_cast<uint8_t>(steps);
  return kLen;
}

bool SetEstimate::decode(const uint8_t* p, uint8_t len) {
  if (len < kLen) return false;
  angle1_cdeg = get_u16(p);
  angle2_cdeg = get_u16(p + 2);
  return true;
}
uint8_t SetEstimate::encode(uint8_t* out, uint8_t cap) const {
  if (cap < kLen) return 0;
  put_u16(out, angle1_cdeg);
  put_u16(out + 2, angle2_cdeg);
  return kLen;
}

// ---------------------------------------------------------------- device -> host

bool DeviceHeartbeat::decode(const uint8_t* p, uint8_t len) {
  if (len < kLen) return false;
  device_time_us = get_u32(p);
  state = p[4];
  faults = get_u16(p + 5);
  rx_frames = get_u16(p + 7);
  rx_errors = get_u16(p + 9);
  tx_dropped = get_u16(p + 11);
  return true;
}
uint8_t DeviceHeartbeat::encode(uint8_t* out, uint8_t cap) const {
  if (cap < kLen) return 0;
  put_u32(out, device_time_us);
  out[4] = state;
  put_u16(out + 5, faults);
  put_u16(out + 7, rx_frames);
  put_u16(out + 9, rx_errors);
  put_u16(out + 11, tx_dropped);
  return kLen;
}

bool HelloReply::decode(const uint8_t* p, uint8_t len) {
  if (len < kLen) return false;
  protocol = p[0];
  protocol_minor = p[1];
  fw_major = p[2];
  fw_minor = p[3];
  fw_patch = p[4];
  memcpy(build_hash, p + 5, sizeof build_hash);
  board = p[13];
  coil_count = p[14];
  gate_count = p[15];
  capabilities = get_u16(p + 16);
  device_time_us = get_u32(p + 18);
  max_payload = p[22];
  return true;
}
uint8_t HelloReply::encode(uint8_t* out, uint8_t cap) const {
  if (cap < kLen) return 0;
  out[0] = protocol;
  out[1] = protocol_minor;
  out[2] = fw_major;
  out[3] = fw_minor;
  out[4] = fw_patch;
  memcpy(out + 5, build_hash, sizeof build_hash);
  out[13] = board;
  out[14] = coil_count;
  out[15] = gate_count;
  put_u16(out + 16, capabilities);
  put_u32(out + 18, device_time_us);
  out[22] = max_payload;
  return kLen;
}

bool Ack::decode(const uint8_t* p, uint8_t len) {
  if (len < kLen) return false;
  acked_seq = get_u16(p);
  acked_type = p[2];
  return true;
}
uint8_t Ack::encode(uint8_t* out, uint8_t cap) const {
  if (cap < kLen) return 0;
  put_u16(out, acked_seq);
  out[2] = acked_type;
  return kLen;
}

bool Nack::decode(const uint8_t* p, uint8_t len) {
  if (len < kLen) return false;
  acked_seq = get_u16(p);
  acked_type = p[2];
  error = p[3];
  return true;
}
uint8_t Nack::encode(uint8_t* out, uint8_t cap) const {
  if (cap < kLen) return 0;
  put_u16(out, acked_seq);
  out[2] = acked_type;
  out[3] = error;
  return kLen;
}

bool ParamValue::decode(const uint8_t* p, uint8_t len) {
  if (len < kLen) return false;
  param = p[0];
  value = get_f32(p + 1);
  return true;
}
uint8_t ParamValue::encode(uint8_t* out, uint8_t cap) const {
  if (cap < kLen) return 0;
  out[0] = param;
  put_f32(out + 1, value);
  return kLen;
}

bool ScenarioStatus::decode(const uint8_t* p, uint8_t len) {
  if (len < kLen) return false;
  device_time_us = get_u32(p);
  scenario = p[4];
  law = p[5];
  state = p[6];
  result = p[7];
  progress_pct = p[8];
  elapsed_us = get_u32(p + 9);
  angle1_cdeg = get_u16(p + 13);
  angle2_cdeg = get_u16(p + 15);
  return true;
}
uint8_t ScenarioStatus::encode(uint8_t* out, uint8_t cap) const {
  if (cap < kLen) return 0;
  put_u32(out, device_time_us);
  out[4] = scenario;
  out[5] = law;
  out[6] = state;
  out[7] = result;
  out[8] = progress_pct;
  put_u32(out + 9, elapsed_us);
  put_u16(out + 13, angle1_cdeg);
  put_u16(out + 15, angle2_cdeg);
  return kLen;
}

bool GateEvent::decode(const uint8_t* p, uint8_t len) {
  if (len < kLen) return false;
  counter = get_u16(p);
  device_time_us = get_u32(p + 2);
  gate = p[6];
  blocked = p[7];
  return true;
}
uint8_t GateEvent::encode(uint8_t* out, uint8_t cap) const {
  if (cap < kLen) return 0;
  put_u16(out, counter);
  put_u32(out + 2, device_time_us);
  out[6] = gate;
  out[7] = blocked;
  return kLen;
}

bool TiltSample::decode(const uint8_t* p, uint8_t len) {
  if (len < kLen) return false;
  counter = get_u16(p);
  device_time_us = get_u32(p + 2);
  roll_cdeg = get_i16(p + 6);
  pitch_cdeg = get_i16(p + 8);
  return true;
}
uint8_t TiltSample::encode(uint8_t* out, uint8_t cap) const {
  if (cap < kLen) return 0;
  put_u16(out, counter);
  put_u32(out + 2, device_time_us);
  put_i16(out + 6, roll_cdeg);
  put_i16(out + 8, pitch_cdeg);
  return kLen;
}

uint8_t CoilState::count() const { return popcount32(energised); }

int16_t CoilState::current_of(uint8_t coil) const {
  if (coil >= kCoilCount) return 0;
  const uint32_t bit = static_cast<uint32_t>(1) << coil;
  if (!(energised & bit)) return 0;
  // Position among the set bits below `coil`.
  return current_ma[popcount32(energised & (bit - 1))];
}

bool CoilState::decode(const uint8_t* p, uint8_t len) {
  if (len < kLen) return false;
  const uint32_t bits = get_u32(p + 6);
  const uint8_t n = popcount32(bits);
  if (len < kLen + 2 * n) return false;
  counter = get_u16(p);
  device_time_us = get_u32(p + 2);
  energised = bits;
  for (uint8_t j = 0; j < n; ++j) current_ma[j] = get_i16(p + kLen + 2 * j);
  return true;
}
uint8_t CoilState::encode(uint8_t* out, uint8_t cap) const {
  const uint8_t n = count();
  if (cap < kLen + 2 * n) return 0;
  put_u16(out, counter);
  put_u32(out + 2, device_time_us);
  put_u32(out + 6, energised);
  for (uint8_t j = 0; j < n; ++j) put_i16(out + kLen + 2 * j, current_ma[j]);
  return static_cast<uint8_t>(kLen + 2 * n);
}

bool MagnetState::decode(const uint8_t* p, uint8_t len) {
  if (len < kLen) return false;
  counter = get_u16(p);
  device_time_us = get_u32(p + 2);
  angle1_cdeg = get_u16(p + 6);
  velocity1_ddeg_s = get_i16(p + 8);
  angle2_cdeg = get_u16(p + 10);
  velocity2_ddeg_s = get_i16(p + 12);
  flags = p[14];
  return true;
}
uint8_t MagnetState::encode(uint8_t* out, uint8_t cap) const {
  if (cap < kLen) return 0;
  put_u16(out, counter);
  put_u32(out + 2, device_time_us);
  put_u16(out + 6, angle1_cdeg);
  put_i16(out + 8, velocity1_ddeg_s);
  put_u16(out + 10, angle2_cdeg);
  put_i16(out + 12, velocity2_ddeg_s);
  out[14] = flags;
  return kLen;
}

bool Fault::decode(const uint8_t* p, uint8_t len) {
  if (len < kLen) return false;
  device_time_us = get_u32(p);
  code = p[4];
  detail = p[5];
  return true;
}
uint8_t Fault::encode(uint8_t* out, uint8_t cap) const {
  if (cap < kLen) return 0;
  put_u32(out, device_time_us);
  out[4] = code;
  out[5] = detail;
  return kLen;
}

void Text::set(uint8_t level_, const char* s) {
  level = level_;
  size_t n = s ? strlen(s) : 0;
  if (n > kMaxText) n = kMaxText;
  text_len = static_cast<uint8_t>(n);
  memcpy(text, s, n);
}

bool Text::decode(const uint8_t* p, uint8_t len) {
  if (len < kLen) return false;
  // The text is the rest of the payload; a frame cannot carry more than 95 bytes of it, but a raw call
  // might pass a longer buffer: take the first 95 bytes.
  uint8_t n = static_cast<uint8_t>(len - kLen);
  if (n > kMaxText) n = kMaxText;
  level = p[0];
  text_len = n;
  memcpy(text, p + kLen, n);
  return true;
}
uint8_t Text::encode(uint8_t* out, uint8_t cap) const {
  if (text_len > kMaxText || cap < kLen + text_len) return 0;
  out[0] = level;
  memcpy(out + kLen, text, text_len);
  return static_cast<uint8_t>(kLen + text_len);
}

}  // namespace emass

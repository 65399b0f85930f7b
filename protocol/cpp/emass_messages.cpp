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

// ---------------------------------------------------------------- COIL_RECORD (SPEC section 3.2.1)

namespace {

const uint8_t kStateRuns = 0x07, kStateNeg = 0x08, kStateCur = 0x10, kStateMask = 0x20;
const uint8_t kRefRun1 = 5, kRefRun2 = 6, kRefState = 7;

// The canonical run bytes of a mask: maximal runs of consecutive coils (no wrap), ascending, split into
// pieces of at most 8; returns their number, 8 if there are more than 7 (then the mask form is used).
// Byte by byte with 8-bit shifts (a 32-bit shift is four instructions on the AVR), zero bytes skipped.
uint8_t runs_of(uint32_t mask, uint8_t runs[7]) {
  uint8_t n = 0;
  uint8_t start = 0;
  uint8_t len = 0;
  for (uint8_t base = 0; base < 32; base = static_cast<uint8_t>(base + 8), mask >>= 8) {
    uint8_t b = static_cast<uint8_t>(mask);
    if (b == 0 && len == 0) continue;
    for (uint8_t i = 0; i < 8; ++i, b = static_cast<uint8_t>(b >> 1)) {
      if (b & 1u) {
        if (len == 0) start = static_cast<uint8_t>(base + i);
        if (++len < 8) continue;
      } else if (len == 0) {
        if (b == 0) break;
        continue;
      }
      if (n == 7) return 8;
      runs[n++] = static_cast<uint8_t>(start | ((len - 1) << 5));
      len = 0;
    }
  }
  if (len) {
    if (n == 7) return 8;
    runs[n++] = static_cast<uint8_t>(start | ((len - 1) << 5));
  }
  return n;
}

uint32_t mask_of_runs(const uint8_t* runs, uint8_t n) {
  uint32_t mask = 0;
  for (uint8_t k = 0; k < n; ++k) {
    uint8_t c = static_cast<uint8_t>(runs[k] & 0x1F);
    for (uint8_t j = 0; j <= (runs[k] >> 5); ++j) {
      mask |= static_cast<uint32_t>(1) << c;
      c = static_cast<uint8_t>((c + 1) & 31);
    }
  }
  return mask;
}

}  // namespace

bool CoilRecordWriter::custom(const CoilOutputs& s) const {
  if (!s.current_ma) return false;
  uint32_t left = s.energised;
  for (const int16_t* c = s.current_ma; left; c += 8, left >>= 8) {
    for (uint8_t b = static_cast<uint8_t>(left), i = 0; b; b = static_cast<uint8_t>(b >> 1), ++i) {
      if ((b & 1u) && static_cast<uint16_t>(c[i]) != level_) return true;
    }
  }
  return false;
}

uint8_t CoilRecordWriter::put_state(const CoilOutputs& s, bool cust, uint8_t* dst, uint8_t room) const {
  uint8_t runs[7];
  const uint8_t r = runs_of(s.energised, runs);
  const uint8_t n_on = cust ? popcount32(s.energised) : 0;
  const uint8_t need = static_cast<uint8_t>(1 + (r <= 7 ? r : 4) + (s.negative ? 4 : 0) + 2 * n_on);
  if (need > room) return 0;
  uint8_t* q = dst + 1;
  uint8_t code;
  if (r <= 7) {
    code = r;
    for (uint8_t k = 0; k < r; ++k) *q++ = runs[k];
  } else {
    code = kStateMask;
    put_u32(q, s.energised);
    q += 4;
  }
  if (s.negative) {
    code |= kStateNeg;
    put_u32(q, s.negative);
    q += 4;
  }
  if (cust) {
    code |= kStateCur;
    uint32_t left = s.energised;
    for (const int16_t* c = s.current_ma; left; c += 8, left >>= 8) {
      for (uint8_t b = static_cast<uint8_t>(left), i = 0; b; b = static_cast<uint8_t>(b >> 1), ++i) {
        if (b & 1u) {
          put_u16(q, static_cast<uint16_t>(c[i]));
          q += 2;
        }
      }
    }
  }
  dst[0] = code;
  return need;
}

void CoilRecordWriter::remember(const CoilOutputs& s, bool cust) {
  // the new state takes the slot of the oldest one when the list is full
  uint8_t n = recent_n_;
  uint8_t slot;
  if (n < kCoilRecordMru) {
    slot = n;
    recent_n_ = static_cast<uint8_t>(n + 1);
  } else {
    n = static_cast<uint8_t>(kCoilRecordMru - 1);
    slot = order_[n];
  }
  for (uint8_t k = n; k > 0; --k) order_[k] = order_[k - 1];
  order_[0] = slot;
  Recent& r = recent_[slot];
  r.energised = s.energised;
  r.negative = s.negative;
  r.custom = cust ? 1 : 0;
}

bool CoilRecordWriter::begin(uint8_t* out, uint8_t cap, uint16_t counter, uint16_t index, uint16_t lost,
                             uint32_t t0_us, uint16_t level_ma, const CoilOutputs& base) {
  out_ = 0;
  len_ = 0;
  recent_n_ = 0;
  if (cap > kMaxPayload) cap = kMaxPayload;
  if (cap < kCoilRecordFixed + 1) return false;
  level_ = level_ma;
  const bool cust = custom(base);
  const uint8_t n = put_state(base, cust, out + kCoilRecordFixed, static_cast<uint8_t>(cap - kCoilRecordFixed));
  if (n == 0) return false;
  put_u16(out, counter);
  put_u16(out + 2, index);
  put_u16(out + 4, lost);
  put_u32(out + 6, t0_us);
  put_u16(out + 10, level_ma);
  out[12] = 0;
  out_ = out;
  cap_ = cap;
  len_ = static_cast<uint8_t>(kCoilRecordFixed + n);
  remember(base, cust);
  return true;
}

bool CoilRecordWriter::add(uint32_t dt_us, const CoilOutputs& s) {
  if (!out_ || out_[12] == 0xFF) return false;
  uint8_t room = static_cast<uint8_t>(cap_ - len_);
  const bool esc = dt_us >= kCoilRecordDtEscape;
  const uint8_t head = esc ? 6 : 2;
  if (room < head) return false;
  uint8_t* q = out_ + len_;
  const uint16_t dt_field = esc ? kCoilRecordDtEscape : static_cast<uint16_t>(dt_us);
  if (esc) put_u32(q + 2, dt_us);
  const bool cust = custom(s);
  uint8_t ref = kRefState;
  uint8_t body = 0;
  if (!cust) {
    const uint32_t e = s.energised, neg = s.negative;
    for (uint8_t j = 1; j < recent_n_; ++j) {
      const uint8_t slot = order_[j];
      const Recent& m = recent_[slot];
      if (m.energised == e && m.negative == neg && !m.custom) {
        // a reference: the state moves to the front of the recent ones
        for (uint8_t k = j; k > 0; --k) order_[k] = order_[k - 1];
        order_[0] = slot;
        put_u16(q, static_cast<uint16_t>(dt_field | ((j - 1) << 13)));
        len_ = static_cast<uint8_t>(len_ + head);
        ++out_[12];
        return true;
      }
    }
    uint8_t runs[7];
    const uint8_t r = s.negative ? 8 : runs_of(s.energised, runs);
    if (r == 1 || r == 2) {
      if (room < head + r) return false;
      ref = static_cast<uint8_t>(kRefRun1 + r - 1);
      for (uint8_t k = 0; k < r; ++k) q[head + k] = runs[k];
      body = r;
    }
  }
  if (ref == kRefState) {
    body = put_state(s, cust, q + head, static_cast<uint8_t>(room - head));
    if (body == 0) return false;
  }
  put_u16(q, static_cast<uint16_t>(dt_field | (ref << 13)));
  len_ = static_cast<uint8_t>(len_ + head + body);
  ++out_[12];
  remember(s, cust);
  return true;
}

int16_t CoilRecordTransition::current_of(uint8_t coil) const {
  if (coil >= kCoilCount) return 0;
  const uint32_t bit = static_cast<uint32_t>(1) << coil;
  if (!(energised & bit)) return 0;
  uint16_t mag = level_ma;
  if (currents) mag = get_u16(currents + 2 * popcount32(energised & (bit - 1)));
  const int16_t v = static_cast<int16_t>(mag > 0x7FFF ? 0x7FFF : mag);
  return (negative & bit) ? static_cast<int16_t>(-v) : v;
}

bool CoilRecordReader::read_state(uint8_t form, State* s) {
  s->negative = 0;
  s->currents = 0;
  if (form != kRefState) {  // one or two run bytes
    const uint8_t r = static_cast<uint8_t>(form - kRefRun1 + 1);
    if (pos_ + r > len_) return false;
    s->energised = mask_of_runs(p_ + pos_, r);
    pos_ = static_cast<uint8_t>(pos_ + r);
    return true;
  }
  if (pos_ >= len_) return false;
  const uint8_t code = p_[pos_++];
  if ((code & 0xC0) || ((code & kStateMask) && (code & kStateRuns))) return false;
  if (code & kStateMask) {
    if (pos_ + 4 > len_) return false;
    s->energised = get_u32(p_ + pos_);
    pos_ = static_cast<uint8_t>(pos_ + 4);
  } else {
    const uint8_t r = code & kStateRuns;
    if (pos_ + r > len_) return false;
    s->energised = mask_of_runs(p_ + pos_, r);
    pos_ = static_cast<uint8_t>(pos_ + r);
  }
  if (code & kStateNeg) {
    if (pos_ + 4 > len_) return false;
    s->negative = get_u32(p_ + pos_);
    pos_ = static_cast<uint8_t>(pos_ + 4);
  }
  if (code & kStateCur) {
    const uint8_t need = static_cast<uint8_t>(2 * popcount32(s->energised));
    if (pos_ + need > len_) return false;
    s->currents = p_ + pos_;
    pos_ = static_cast<uint8_t>(pos_ + need);
  }
  return true;
}

bool CoilRecordReader::walk(bool resolve, CoilRecordTransition* out) {
  State s;
  if (!base_read_) {
    pos_ = kCoilRecordFixed;
    time_ = t0_us;
    if (!read_state(kRefState, &s)) return false;
    base_read_ = true;
    recent_[0] = s;
    recent_n_ = 1;
  } else {
    if (done_ >= n) return false;
    if (pos_ + 2 > len_) return false;
    const uint16_t tok = get_u16(p_ + pos_);
    pos_ = static_cast<uint8_t>(pos_ + 2);
    uint32_t dt = tok & kCoilRecordDtEscape;
    const uint8_t ref = static_cast<uint8_t>(tok >> 13);
    if (dt == kCoilRecordDtEscape) {
      if (pos_ + 4 > len_) return false;
      dt = get_u32(p_ + pos_);
      pos_ = static_cast<uint8_t>(pos_ + 4);
    }
    time_ += dt;
    if (ref < kRefRun1) {
      const uint8_t j = static_cast<uint8_t>(ref + 1);
      if (j >= recent_n_) return false;  // a state the record does not have
      s = recent_[j];
      for (uint8_t k = j; k > 0; --k) recent_[k] = recent_[k - 1];
      recent_[0] = s;
    } else {
      if (!read_state(ref, &s)) return false;
      uint8_t m = recent_n_ < kCoilRecordMru ? recent_n_ : static_cast<uint8_t>(kCoilRecordMru - 1);
      for (uint8_t k = m; k > 0; --k) recent_[k] = recent_[k - 1];
      recent_[0] = s;
      recent_n_ = static_cast<uint8_t>(m + 1);
    }
    ++done_;
  }
  if (resolve) {
    out->index = static_cast<uint16_t>(index + done_);
    out->time_us = time_;
    out->energised = s.energised;
    out->negative = s.negative;
    out->currents = s.currents;
    out->level_ma = level_ma;
  }
  return true;
}

bool CoilRecordReader::begin(const uint8_t* p, uint8_t len) {
  p_ = p;
  len_ = len;
  if (len < kCoilRecordFixed + 1) return false;
  counter = get_u16(p);
  index = get_u16(p + 2);
  lost = get_u16(p + 4);
  t0_us = get_u32(p + 6);
  level_ma = get_u16(p + 10);
  n = p[12];
  // one pass over everything checks it; then the reader starts again at the base state
  base_read_ = false;
  done_ = 0;
  do {
    if (!walk(false, 0)) return false;
  } while (done_ < n);
  base_read_ = false;
  done_ = 0;
  return true;
}

bool CoilRecordReader::next(CoilRecordTransition* out) { return walk(true, out); }

}  // namespace emass

// Frame encoder and incremental decoder (SPEC section 2 and 2.1).
#include "emass_frame.h"

#include <string.h>

#include "emass_bytes.h"
#include "emass_messages.h"

#ifdef __AVR__
#include <avr/pgmspace.h>
#define EMASS_PROGMEM PROGMEM
#define EMASS_READ_TABLE(p) pgm_read_byte(p)
#else
#define EMASS_PROGMEM
#define EMASS_READ_TABLE(p) (*(p))
#endif

namespace emass {

// The encoder below never has to split a COBS block (a code byte of 0xFF) because a frame is shorter
// than 254 bytes; for the same reason a 0xFF code from the wire can never be part of a valid frame.
typedef char emass_frame_fits_one_cobs_block[kMaxFrame < 254 ? 1 : -1];

namespace {

const uint8_t kUnknown = 0xFF;

// Minimum payload length (the fixed part) per known type; kUnknown for types this direction does not know.
// Tables instead of a switch: 27 bytes of flash, shared by every type.
const uint8_t kToDeviceFirst = 0x01;
const uint8_t kToDeviceMinLen[] EMASS_PROGMEM = {
    1,  // 0x01 HELLO
    4,  // 0x02 HEARTBEAT (host layout)
    0,  // 0x03 ARM
    0,  // 0x04 DISARM
    0,  // 0x05 ESTOP
    5,  // 0x06 SET_PARAM
    1,  // 0x07 GET_PARAM
    5,  // 0x08 SET_COIL
    9,  // 0x09 RUN_SCENARIO (+ n1 + n2)
    0,  // 0x0A STOP_SCENARIO
    0,  // 0x0B TARE_TILT
    2,  // 0x0C STEP_MAGNET
    4,  // 0x0D SET_ESTIMATE
    0,  // 0x0E CLEAR_FAULTS
};
const uint8_t kToHostFirst = 0x41;
const uint8_t kToHostMinLen[] EMASS_PROGMEM = {
    23,  // 0x41 HELLO_REPLY
    3,   // 0x42 ACK
    4,   // 0x43 NACK
    5,   // 0x44 PARAM_VALUE
    17,  // 0x45 SCENARIO_STATUS
    8,   // 0x46 GATE_EVENT
    10,  // 0x47 TILT_SAMPLE
    10,  // 0x48 COIL_STATE (+ 2 * popcount(energised))
    15,  // 0x49 MAGNET_STATE
    6,   // 0x4A FAULT
    1,   // 0x4B TEXT (+ 0..95 bytes of text)
    14,  // 0x4C COIL_RECORD (+ the base state's fields and the entries)
};
const uint8_t kDeviceHeartbeatLen = 13;
const int kMaxCoilsInScenario = 64;  // n1 + n2 of RUN_SCENARIO (SPEC 3.3)

uint8_t min_payload_len(Direction dir, uint8_t type) {
  if (dir == kToDevice) {
    uint8_t i = static_cast<uint8_t>(type - kToDeviceFirst);
    return i < sizeof kToDeviceMinLen ? EMASS_READ_TABLE(&kToDeviceMinLen[i]) : kUnknown;
  }
  if (type == kHeartbeat) return kDeviceHeartbeatLen;
  uint8_t i = static_cast<uint8_t>(type - kToHostFirst);
  return i < sizeof kToHostMinLen ? EMASS_READ_TABLE(&kToHostMinLen[i]) : kUnknown;
}

}  // namespace

bool is_known_type(Direction dir, uint8_t type) { return min_payload_len(dir, type) != kUnknown; }

bool payload_length_ok(Direction dir, uint8_t type, const uint8_t* payload, uint8_t len) {
  uint8_t min_len = min_payload_len(dir, type);
  if (min_len == kUnknown || len < min_len) return false;
  // The two messages whose variable part has a count in the fixed part; bytes after the counted part are
  // accepted (SPEC section 7), like trailing bytes of fixed-size messages.
  if (dir == kToHost && type == kCoilState) {
    return len >= min_len + 2 * popcount32(get_u32(payload + 6));  // energised at offset 6
  }
  if (dir == kToHost && type == kCoilRecord) {
    CoilRecordReader r;
    return r.begin(payload, len);
  }
  if (dir == kToDevice && type == kRunScenario) {
    const int n = payload[7] + payload[8];  // n1, n2
    return n <= kMaxCoilsInScenario && len >= min_len + n;
  }
  return true;
}

namespace {

// COBS on the fly: `code_at` is where the current block's code byte goes, `code` its value so far. Pointers,
// not indices, and one small step per byte: this loop is what the firmware pays per transmitted byte.
struct CobsWriter {
  uint8_t* code_at;
  uint8_t* p;
  uint8_t code;
};

#if defined(__GNUC__)
__attribute__((always_inline))
#endif
inline void cobs_put(CobsWriter& w, uint8_t b) {
  if (b == 0) {
    *w.code_at = w.code;
    w.code_at = w.p++;
    w.code = 1;
  } else {
    *w.p++ = b;
    ++w.code;
  }
}

}  // namespace

size_t encode_frame(uint8_t type, uint16_t seq, const uint8_t* payload, uint8_t len, uint8_t* out,
                    size_t out_cap) {
  if (len > kMaxPayload || out == 0 || (len != 0 && payload == 0) || out_cap < wire_len(len)) return 0;
  const uint8_t header[kHeaderLen] = {kProtocolVersion, type, static_cast<uint8_t>(seq),
                                      static_cast<uint8_t>(seq >> 8)};
  CobsWriter w = {out, out + 1, 1};
  uint16_t crc = 0;
  for (uint8_t i = 0; i < kHeaderLen; ++i) {
    crc = crc16_step(crc, header[i]);
    cobs_put(w, header[i]);
  }
  for (const uint8_t* q = payload; q != payload + len; ++q) {
    const uint8_t b = *q;
    crc = crc16_step(crc, b);
    cobs_put(w, b);
  }
  cobs_put(w, static_cast<uint8_t>(crc));
  cobs_put(w, static_cast<uint8_t>(crc >> 8));
  *w.code_at = w.code;
  *w.p++ = 0;
  return static_cast<size_t>(w.p - out);
}

const uint8_t FrameEncoder::kInPlace;

void FrameEncoder::put(uint8_t b) {
  if (b == 0) {
    buf_[code_at_] = code_;
    code_at_ = p_++;
    code_ = 1;
  } else {
    buf_[p_++] = b;
    ++code_;
  }
}

void FrameEncoder::begin(uint8_t* buf, uint8_t type, uint16_t seq, uint8_t len) {
  buf_ = buf;
  code_at_ = 0;
  p_ = 1;
  code_ = 1;
  crc_ = 0;
  in_ = kInPlace;
  end_ = static_cast<uint8_t>(kInPlace + (len > kMaxPayload ? kMaxPayload : len));
  done_ = false;
  const uint8_t header[kHeaderLen] = {kProtocolVersion, type, static_cast<uint8_t>(seq),
                                      static_cast<uint8_t>(seq >> 8)};
  for (uint8_t i = 0; i < kHeaderLen; ++i) {
    crc_ = crc16_step(crc_, header[i]);
    put(header[i]);
  }
}

bool FrameEncoder::step(uint8_t max_bytes) {
  if (done_) return true;
  // the state in locals: stores through buf_ may alias the members (char aliasing), which would make the
  // compiler reload them after every byte (twice the cycles on the AVR)
  uint8_t* const buf = buf_;
  CobsWriter w = {buf + code_at_, buf + p_, code_};
  uint16_t crc = crc_;
  const uint8_t* q = buf + in_;
  const uint8_t* const end = buf + end_;
  const uint8_t* const stop = end - q > max_bytes ? q + max_bytes : end;
  while (q != stop) {
    const uint8_t b = *q++;  // read before the writes behind it reach this byte
    crc = crc16_step(crc, b);
    cobs_put(w, b);
  }
  in_ = static_cast<uint8_t>(q - buf);
  if (q == end) {
    cobs_put(w, static_cast<uint8_t>(crc));
    cobs_put(w, static_cast<uint8_t>(crc >> 8));
    *w.code_at = w.code;
    *w.p++ = 0;
    done_ = true;
  }
  code_at_ = static_cast<uint8_t>(w.code_at - buf);
  p_ = static_cast<uint8_t>(w.p - buf);
  code_ = w.code;
  crc_ = crc;
  return done_;
}

FrameDecoder::FrameDecoder(Direction dir) : flags_(dir == kToDevice ? kFlagToDevice : 0) { reset(); }

void FrameDecoder::reset() {
  memset(buf_, 0, sizeof buf_);
  enc_count_ = 0;
  len_ = 0;
  code_left_ = 0;
  crc_ = 0;
  flags_ &= kFlagToDevice;  // reason kRejectNone
  memset(&stats_, 0, sizeof stats_);
}

void FrameDecoder::drop(uint8_t reason, uint16_t* counter) {
  ++*counter;
  set_reason(reason);
  len_ = 0;  // payload_len() is 0 after a drop; buf_ still holds the header for last_rejection()
}

Rejection FrameDecoder::last_rejection() const {
  Rejection r;
  const uint8_t why = reason();
  r.reason = why;
  // type and seq are only trustworthy once the CRC matched; buf_ keeps the header until the next frame starts.
  const bool header_valid = why == kRejectBadVersion || why == kRejectUnknownType || why == kRejectBadLength;
  r.type = header_valid ? buf_[1] : 0;
  r.seq = header_valid ? get_u16(buf_ + 2) : 0;
  return r;
}

bool FrameDecoder::push(uint8_t byte) {
  set_reason(kRejectNone);
  if (byte != 0) {
    if (flags_ & kFlagSkipping) {  // inside an oversize frame: count, do not buffer
      ++stats_.bytes_discarded;
      return false;
    }
    if (enc_count_ == 0) {  // first byte of a frame: forget the previous one
      len_ = 0;
      code_left_ = 0;
      crc_ = 0;
    } else if (enc_count_ == kMaxEncoded) {
      // The 104th encoded byte: no valid frame is this long (SPEC 2.1). Drop now, skip to the delimiter.
      stats_.bytes_discarded += static_cast<uint32_t>(enc_count_) + 1;
      drop(kRejectOversize, &stats_.oversize);
      enc_count_ = 0;
      flags_ |= kFlagSkipping;
      return false;
    }
    ++enc_count_;
    if (code_left_ == 0) {
      // A code byte: the block before it (if any) ended in an implicit zero. (A 0xFF code, "254 data bytes,
      // no zero", can never complete within kMaxEncoded bytes, so it always ends as bad_cobs or oversize and
      // needs no case of its own.)
      if (enc_count_ > 1) append(0);
      code_left_ = static_cast<uint8_t>(byte - 1);
    } else {
      append(byte);
      --code_left_;
    }
    // len_ <= enc_count_ - 1 <= kMaxFrame: every encoded byte yields at most one decoded byte and the first
    // yields none, so buf_ cannot overflow.
    return false;
  }

  // Delimiter.
  if (flags_ & kFlagSkipping) {
    flags_ &= static_cast<uint8_t>(~kFlagSkipping);
    return false;
  }
  if (enc_count_ == 0) return false;  // delimiter run / leading delimiter: ignored, not an error
  bool ok = finish_frame();
  enc_count_ = 0;
  code_left_ = 0;
  return ok;
}

bool FrameDecoder::finish_frame() {
  const uint8_t encoded = enc_count_;
  if (code_left_ != 0) {
    drop(kRejectBadCobs, &stats_.bad_cobs);  // the last code byte points past the delimiter
  } else if (len_ < kMinFrame) {
    drop(kRejectTooShort, &stats_.too_short);
  } else if (crc_ != get_u16(buf_ + len_ - kCrcLen)) {  // crc_ covers buf_[0 .. len_ - 2) (append)
    drop(kRejectBadCrc, &stats_.bad_crc);
  } else {
    const uint8_t plen = static_cast<uint8_t>(len_ - kMinFrame);
    const uint8_t type = buf_[1];
    if (buf_[0] != kProtocolVersion) {
      drop(kRejectBadVersion, &stats_.bad_version);
    } else if (!is_known_type(direction(), type)) {
      drop(kRejectUnknownType, &stats_.unknown_type);
    } else if (!payload_length_ok(direction(), type, buf_ + kHeaderLen, plen)) {
      drop(kRejectBadLength, &stats_.bad_length);
    } else {
      ++stats_.frames;
      return true;
    }
  }
  stats_.bytes_discarded += encoded;
  return false;
}

}  // namespace emass

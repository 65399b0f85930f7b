// E-MASS coil-driver protocol v1, framing layer (protocol/SPEC.md section 2).
//
//   wire  := COBS(frame) 0x00
//   frame := version:u8 type:u8 seq:u16 payload:u8[0..96] crc:u16      (little-endian, CRC-16/XMODEM)
//
// Shared by the firmware (avr-g++ 5.4, -std=gnu++11) and the host tests: C++11, <stdint.h>/<stddef.h> only,
// no heap, no STL, no exceptions, no RTTI, no virtual functions.
#ifndef EMASS_FRAME_H
#define EMASS_FRAME_H

#include <stddef.h>
#include <stdint.h>

namespace emass {

const uint8_t kProtocolVersion = 1;  // header `version` (major)
const uint8_t kProtocolMinor = 1;    // HELLO_REPLY.protocol_minor of this implementation (1: COIL_RECORD)
const uint8_t kMaxPayload = 96;      // MAX_PAYLOAD
const uint8_t kHeaderLen = 4;        // version, type, seq
const uint8_t kCrcLen = 2;
const uint8_t kMinFrame = kHeaderLen + kCrcLen;               // 6: MIN_FRAME
const uint8_t kMaxFrame = kHeaderLen + kMaxPayload + kCrcLen;  // 102: decoded frame
const uint8_t kMaxEncoded = kMaxFrame + 1;                     // 103: COBS adds one byte below 254 bytes
const uint8_t kMaxWire = kMaxEncoded + 1;                      // 104: with the 0x00 delimiter

// Wire length of a frame carrying `payload_len` bytes (COBS of n < 254 bytes is exactly n + 1 bytes).
inline size_t wire_len(uint8_t payload_len) { return static_cast<size_t>(payload_len) + kMinFrame + 2; }

// Message types (SPEC section 3). 0x01..0x3F host->device, 0x40..0x7F device->host, HEARTBEAT both ways.
enum MsgType {
  kHello = 0x01,
  kHeartbeat = 0x02,
  kArm = 0x03,
  kDisarm = 0x04,
  kEstop = 0x05,
  kSetParam = 0x06,
  kGetParam = 0x07,
  kSetCoil = 0x08,
  kRunScenario = 0x09,
  kStopScenario = 0x0A,
  kTareTilt = 0x0B,
  kStepMagnet = 0x0C,
  kSetEstimate = 0x0D,
  kClearFaults = 0x0E,
  kHelloReply = 0x41,
  kAck = 0x42,
  kNack = 0x43,
  kParamValue = 0x44,
  kScenarioStatus = 0x45,
  kGateEvent = 0x46,
  kTiltSample = 0x47,
  kCoilState = 0x48,
  kMagnetState = 0x49,
  kFault = 0x4A,
  kText = 0x4B,
  kCoilRecord = 0x4C,
};

// Which way a decoder's frames travel: it selects the known types and the HEARTBEAT layout.
// The host decodes kToHost frames; the device decodes kToDevice frames.
enum Direction { kToHost = 0, kToDevice = 1 };

// Receiver counters of SPEC section 2.1; each dropped or delivered frame increments exactly one of the
// uint16_t counters (they wrap at 2^16 like the device's HEARTBEAT counters).
struct DecoderStats {
  uint16_t frames;
  uint16_t bad_cobs;
  uint16_t too_short;
  uint16_t bad_crc;
  uint16_t bad_version;
  uint16_t unknown_type;
  uint16_t bad_length;
  uint16_t oversize;
  uint32_t bytes_discarded;  // non-delimiter wire bytes of dropped frames

  // Number of dropped frames (the Python DecoderStats.resyncs), mod 2^16.
  uint16_t resyncs() const {
    return static_cast<uint16_t>(bad_cobs + too_short + bad_crc + bad_version + unknown_type + bad_length +
                                 oversize);
  }
};

// Why the frame completed by the last push() was dropped.
enum RejectReason {
  kRejectNone = 0,  // the last push() did not complete a dropped frame
  kRejectBadCobs,
  kRejectTooShort,
  kRejectBadCrc,
  kRejectBadVersion,
  kRejectUnknownType,  // CRC-valid: type and seq are trustworthy, a device NACKs UNKNOWN_TYPE for commands
  kRejectBadLength,    // CRC-valid: type and seq are trustworthy, a device NACKs BAD_LENGTH
  kRejectOversize,     // reported on the byte that made the frame too long
};

struct Rejection {
  uint8_t reason;  // RejectReason
  uint8_t type;    // frame type; meaningful for kRejectBadVersion, kRejectUnknownType, kRejectBadLength
  uint16_t seq;    // frame seq; same condition
};

// CRC-16/XMODEM (poly 0x1021, init 0, no reflection, no xorout). On AVR crc16_update uses avr-libc's
// _crc_xmodem_update; crc16_update_portable is the host implementation, compiled everywhere so that the two
// can be compared on the target.
uint16_t crc16_update_portable(uint16_t crc, uint8_t byte);
uint16_t crc16_update(uint16_t crc, uint8_t byte);

// The same update (crc16_update_portable's formula), always inlined: the encoder and the decoder run it once per
// byte, and on the AVR a call costs as much as the update itself.
#if defined(__GNUC__)
__attribute__((always_inline))
#endif
inline uint16_t crc16_step(uint16_t crc, uint8_t byte) {
  // crc16_update_portable byte by byte: after the swap and the xor, with lo/hi the two bytes,
  // crc ^= (crc & 0xFF) >> 4 touches lo only; crc ^= crc << 12 puts lo's low nibble into hi's high nibble;
  // crc ^= (crc & 0xFF) << 5 is lo << 5 into lo and lo >> 3 into hi. 8-bit shifts by constants are short
  // inline sequences on the AVR, where the 16-bit ones are loops.
  uint8_t lo = static_cast<uint8_t>((crc >> 8) ^ byte);
  uint8_t hi = static_cast<uint8_t>(crc);
#if defined(__AVR__)
  // avr-gcc -Os promotes these to 16-bit shift loops (~45 cycles); the same four steps in 8-bit registers
  // take 19 cycles (checked on the target by the decoder's vectors in tests/protocol/cpp/avr_probe.cpp)
  uint8_t t;
  __asm__(
      "mov %[t], %[lo]\n\tswap %[t]\n\tandi %[t], 0x0F\n\teor %[lo], %[t]\n\t"
      "mov %[t], %[lo]\n\tswap %[t]\n\tandi %[t], 0xF0\n\teor %[hi], %[t]\n\t"
      "mov %[t], %[lo]\n\tlsr %[t]\n\tlsr %[t]\n\tlsr %[t]\n\teor %[hi], %[t]\n\t"
      "mov %[t], %[lo]\n\tswap %[t]\n\tandi %[t], 0xF0\n\tlsl %[t]\n\teor %[lo], %[t]"
      : [lo] "+r"(lo), [hi] "+r"(hi), [t] "=&d"(t));
#else
  lo = static_cast<uint8_t>(lo ^ (lo >> 4));
  hi = static_cast<uint8_t>(hi ^ (lo << 4) ^ (lo >> 3));
  lo = static_cast<uint8_t>(lo ^ (lo << 5));
#endif
  return static_cast<uint16_t>((hi << 8) | lo);
}
uint16_t crc16(const uint8_t* data, size_t len);

// Frames a payload in place and in steps, for a sender whose loop cannot afford a whole frame in one pass
// (the firmware's COIL_RECORD: ~4,800 AVR cycles for 96 bytes). The payload lies at
// buf[kInPlace .. kInPlace + len); begin() encodes the header, each step() up to max_bytes more payload
// bytes, the last one also the CRC and the delimiter; then the wire_len(len) wire bytes start at buf[0].
// COBS writes one byte per byte it reads and starts kInPlace - 3 bytes behind the payload, so it never
// overwrites a byte it has not read yet. The result is byte for byte encode_frame()'s.
class FrameEncoder {
 public:
  static const uint8_t kInPlace = 8;
  void begin(uint8_t* buf, uint8_t type, uint16_t seq, uint8_t len);
  // True once the frame is complete (also for every call after that).
  bool step(uint8_t max_bytes);
  bool done() const { return done_; }
  uint8_t length() const { return done_ ? p_ : 0; }

 private:
  void put(uint8_t b);
  uint8_t* buf_ = 0;
  uint8_t code_at_ = 0;
  uint8_t p_ = 0;
  uint8_t code_ = 0;
  uint8_t in_ = 0;
  uint8_t end_ = 0;
  uint16_t crc_ = 0;
  bool done_ = true;
};

// Encodes one frame (header, payload, CRC, COBS, trailing 0x00) straight into `out`.
// Returns the number of bytes written (== wire_len(len)), or 0 if len > kMaxPayload, out is null, or
// out_cap < wire_len(len). `payload` may be null when len == 0; it must not overlap `out`.
size_t encode_frame(uint8_t type, uint16_t seq, const uint8_t* payload, uint8_t len, uint8_t* out,
                    size_t out_cap);

// True if a receiver of direction `dir` knows `type` (SPEC section 3).
bool is_known_type(Direction dir, uint8_t type);

// Checks a known type's payload length against SPEC section 3 (fixed part present; COIL_STATE:
// 10 + 2*popcount(energised); RUN_SCENARIO: 9 + n1 + n2 with n1 + n2 <= 64). Longer payloads are accepted
// (SPEC section 7). False for unknown types.
bool payload_length_ok(Direction dir, uint8_t type, const uint8_t* payload, uint8_t len);

// Incremental frame decoder: one byte at a time into a fixed buffer (COBS is undone as bytes arrive), never
// reads or writes out of bounds whatever bytes arrive, never allocates, never blocks.
//
//   emass::FrameDecoder rx(emass::kToDevice);
//   while (Serial.available()) {
//     if (rx.push(Serial.read())) handle(rx.type(), rx.seq(), rx.payload(), rx.payload_len());
//     else if (rx.last_rejection().reason == emass::kRejectUnknownType) nack(...);
//   }
class FrameDecoder {
 public:
  explicit FrameDecoder(Direction dir);

  // Feeds one wire byte. Returns true when it completed a valid frame; type(), seq(), payload() and
  // payload_len() then describe it until the next push().
  bool push(uint8_t byte);

  uint8_t type() const { return buf_[1]; }
  uint16_t seq() const { return static_cast<uint16_t>(buf_[2] | (buf_[3] << 8)); }
  const uint8_t* payload() const { return buf_ + kHeaderLen; }
  uint8_t payload_len() const { return len_ >= kMinFrame ? static_cast<uint8_t>(len_ - kMinFrame) : 0; }

  const DecoderStats& stats() const { return stats_; }
  // The outcome of the last push(): reason kRejectNone unless that push dropped a frame. Built on demand
  // from the frame header still in the buffer (saves 3 bytes of RAM per decoder).
  Rejection last_rejection() const;
  Direction direction() const { return (flags_ & kFlagToDevice) ? kToDevice : kToHost; }

  // Forgets a partial frame (not counted) and zeroes the stats.
  void reset();

 private:
  // flags_: bit 0 direction, bit 1 skipping an oversize frame, bits 4..7 the RejectReason of the last push()
  // (packed there so that the running CRC's two bytes keep the decoder at 128 bytes).
  enum { kFlagToDevice = 1, kFlagSkipping = 2, kReasonShift = 4, kReasonMask = 0xF0 };

  bool finish_frame();
  void drop(uint8_t reason, uint16_t* counter);
  uint8_t reason() const { return static_cast<uint8_t>(flags_ >> kReasonShift); }
  void set_reason(uint8_t r) {
    flags_ = static_cast<uint8_t>((flags_ & ~kReasonMask) | (r << kReasonShift));
  }
  // Appends a decoded byte. The CRC runs two bytes behind the buffer: when the delimiter arrives it covers
  // every byte but the last two (the frame's CRC field), so no pass over the frame is left for the delimiter.
#if defined(__GNUC__)
  __attribute__((always_inline))
#endif
  void append(uint8_t b) {
    if (len_ >= kCrcLen) crc_ = crc16_step(crc_, buf_[len_ - kCrcLen]);
    buf_[len_++] = b;
  }

  uint8_t buf_[kMaxFrame];  // decoded frame: header, payload, CRC
  uint8_t enc_count_;       // encoded bytes received for the current frame
  uint8_t len_;             // decoded bytes in buf_
  uint8_t code_left_;       // data bytes still to come in the current COBS block (0: next byte is a code)
  uint8_t flags_;           // see kFlag*, kReason*
  uint16_t crc_;            // CRC-16 of buf_[0 .. len_ - 2): updated per byte (append)
  DecoderStats stats_;
};

}  // namespace emass

#endif  // EMASS_FRAME_H

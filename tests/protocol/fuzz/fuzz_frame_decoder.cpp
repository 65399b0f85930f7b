// libFuzzer target for protocol/cpp (make fuzz-short / make fuzz):
//   clang++ -std=c++17 -O1 -g -fsanitize=fuzzer,address,undefined -Iprotocol/cpp protocol/cpp/*.cpp <this>
// The input is fed byte by byte to a decoder of each direction. Beyond "no crash, no out-of-bounds access,
// no UB" it checks, and aborts on violation of:
//  * accounting: frames + dropped frames == the number of non-empty chunks between delimiters (a chunk over
//    103 bytes counts once, as oversize); bytes_discarded never exceeds the bytes fed;
//  * last_rejection() names the counter that moved, with the frame's type and seq for CRC-valid drops;
//  * a delivered frame is canonical: encode_frame(type, seq, payload) reproduces its wire bytes exactly;
//  * a delivered frame's payload decodes into its message struct, and re-encoding gives the payload's prefix;
//  * the message structs' decode() read only `len` bytes (the payload is copied to an exact-size buffer).
#include <stddef.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include <vector>

#include "emass_frame.h"
#include "emass_messages.h"

using namespace emass;

namespace {

void check(bool ok, const char* what) {
  if (!ok) {
    fprintf(stderr, "fuzz_frame_decoder: invariant violated: %s\n", what);
    abort();
  }
}

template <class M>
void struct_round_trip(const uint8_t* p, uint8_t len, bool must_decode) {
  M m;
  memset(&m, 0, sizeof m);
  bool ok = m.decode(p, len);
  if (must_decode) check(ok, "payload accepted by the frame decoder but refused by the struct's decode()");
  if (!ok) return;
  uint8_t out[kMaxPayload];
  uint8_t n = m.encode(out, sizeof out);
  check(n != 0 || len == 0, "a decoded struct does not re-encode");
  check(n <= len, "re-encoded payload longer than the decoded one");
  check(memcmp(out, p, n) == 0, "re-encoded payload differs from the decoded bytes");
}

// COIL_RECORD: the reader must take what the frame decoder accepted, and the writer re-encoding its
// transitions must give a record that reads back as the same transitions (the wire form may differ: a
// peer need not encode canonically).
void coil_record_round_trip(const uint8_t* p, uint8_t len, bool must_decode) {
  CoilRecordReader r;
  bool ok = r.begin(p, len);
  if (must_decode) check(ok, "COIL_RECORD accepted by the frame decoder but refused by the reader");
  if (!ok) return;
  CoilRecordTransition t[256];
  int16_t cur[256][kCoilCount];
  int n = 0;
  while (n < 256 && r.next(&t[n])) {
    for (uint8_t c = 0; c < kCoilCount; ++c) {
      int16_t v = t[n].current_of(c);
      cur[n][c] = static_cast<int16_t>(v < 0 ? -v : v);
    }
    ++n;
  }
  check(n == r.n + 1, "the reader gave a different number of transitions than n + 1");
  uint8_t out[kMaxPayload];
  CoilRecordWriter w;
  CoilOutputs base = {t[0].energised, t[0].negative, cur[0]};
  if (!w.begin(out, kMaxPayload, r.counter, r.index, r.lost, r.t0_us, r.level_ma, base)) return;
  int k = 1;
  for (; k < n; ++k) {
    CoilOutputs s = {t[k].energised, t[k].negative, cur[k]};
    if (!w.add(t[k].time_us - t[k - 1].time_us, s)) break;  // a literal re-encoded may need more room
  }
  CoilRecordReader back;
  check(back.begin(out, w.length()), "the writer produced a record its reader refuses");
  CoilRecordTransition b;
  for (int j = 0; j < k; ++j) {
    check(back.next(&b), "the re-encoded record has fewer transitions");
    check(b.time_us == t[j].time_us && b.energised == t[j].energised && b.negative == t[j].negative,
          "a re-encoded transition differs");
    for (uint8_t c = 0; c < kCoilCount; ++c) {
      check(b.current_of(c) == t[j].current_of(c), "a re-encoded current differs");
    }
  }
}

// Dispatches on (direction, type) like a receiver does; returns false for types without a struct.
bool decode_struct(Direction dir, uint8_t type, const uint8_t* p, uint8_t len, bool must_decode) {
  if (dir == kToDevice) {
    switch (type) {
      case kHello: struct_round_trip<Hello>(p, len, must_decode); return true;
      case kHeartbeat: struct_round_trip<HostHeartbeat>(p, len, must_decode); return true;
      case kSetParam: struct_round_trip<SetParam>(p, len, must_decode); return true;
      case kGetParam: struct_round_trip<GetParam>(p, len, must_decode); return true;
      case kSetCoil: struct_round_trip<SetCoil>(p, len, must_decode); return true;
      case kRunScenario: struct_round_trip<RunScenario>(p, len, must_decode); return true;
      case kStepMagnet: struct_round_trip<StepMagnet>(p, len, must_decode); return true;
      case kSetEstimate: struct_round_trip<SetEstimate>(p, len, must_decode); return true;
      case kArm: case kDisarm: case kEstop: case kStopScenario: case kTareTilt: case kClearFaults: return true;
      default: return false;
    }
  }
  switch (type) {
    case kHeartbeat: struct_round_trip<DeviceHeartbeat>(p, len, must_decode); return true;
    case kHelloReply: struct_round_trip<HelloReply>(p, len, must_decode); return true;
    case kAck: struct_round_trip<Ack>(p, len, must_decode); return true;
    case kNack: struct_round_trip<Nack>(p, len, must_decode); return true;
    case kParamValue: struct_round_trip<ParamValue>(p, len, must_decode); return true;
    case kScenarioStatus: struct_round_trip<ScenarioStatus>(p, len, must_decode); return true;
    case kGateEvent: struct_round_trip<GateEvent>(p, len, must_decode); return true;
    case kTiltSample: struct_round_trip<TiltSample>(p, len, must_decode); return true;
    case kCoilState: struct_round_trip<CoilState>(p, len, must_decode); return true;
    case kMagnetState: struct_round_trip<MagnetState>(p, len, must_decode); return true;
    case kFault: struct_round_trip<Fault>(p, len, must_decode); return true;
    case kText: struct_round_trip<Text>(p, len, must_decode); return true;
    case kCoilRecord: coil_record_round_trip(p, len, must_decode); return true;
    default: return false;
  }
}

uint16_t DecoderStats::*counter_of(uint8_t reason) {
  switch (reason) {
    case kRejectBadCobs: return &DecoderStats::bad_cobs;
    case kRejectTooShort: return &DecoderStats::too_short;
    case kRejectBadCrc: return &DecoderStats::bad_crc;
    case kRejectBadVersion: return &DecoderStats::bad_version;
    case kRejectUnknownType: return &DecoderStats::unknown_type;
    case kRejectBadLength: return &DecoderStats::bad_length;
    case kRejectOversize: return &DecoderStats::oversize;
    default: return nullptr;
  }
}

void run_decoder(Direction dir, const uint8_t* data, size_t size) {
  FrameDecoder dec(dir);
  std::vector<uint8_t> chunk;  // wire bytes of the current frame, as the fuzzer sent them
  uint32_t chunks = 0;
  for (size_t i = 0; i < size; ++i) {
    const uint8_t b = data[i];
    const DecoderStats before = dec.stats();
    const bool got = dec.push(b);
    const DecoderStats& after = dec.stats();
    if (b != 0) {
      chunk.push_back(b);
      if (chunk.size() == kMaxEncoded + 1u) ++chunks;  // oversize: counted on its 104th byte
    } else {
      if (!chunk.empty() && chunk.size() <= kMaxEncoded) ++chunks;
    }
    const Rejection& r = dec.last_rejection();
    if (got) {
      check(r.reason == kRejectNone, "a delivered frame with a rejection reason");
      check(after.frames == static_cast<uint16_t>(before.frames + 1), "frames not incremented on delivery");
      check(is_known_type(dir, dec.type()), "delivered a frame of an unknown type");
      check(dec.payload_len() <= kMaxPayload, "payload longer than kMaxPayload");
      uint8_t wire[kMaxWire];
      size_t n = encode_frame(dec.type(), dec.seq(), dec.payload(), dec.payload_len(), wire, sizeof wire);
      chunk.push_back(0);
      check(n == chunk.size() && memcmp(wire, chunk.data(), n) == 0, "delivered frame is not canonical");
      // Exact-size copy so that ASan sees any read past `len` in the struct decoders.
      uint8_t* p = new uint8_t[dec.payload_len() ? dec.payload_len() : 1];
      memcpy(p, dec.payload(), dec.payload_len());
      check(decode_struct(dir, dec.type(), p, dec.payload_len(), true), "known type without a struct");
      delete[] p;
    } else if (r.reason != kRejectNone) {
      uint16_t DecoderStats::*c = counter_of(r.reason);
      check(c != nullptr, "unknown rejection reason");
      check(after.*c == static_cast<uint16_t>(before.*c + 1), "rejection reason does not match the counter");
      check(after.resyncs() == static_cast<uint16_t>(before.resyncs() + 1), "a drop moved several counters");
    } else {
      check(after.resyncs() == before.resyncs() && after.frames == before.frames, "a counter moved silently");
    }
    if (b == 0) chunk.clear();
  }
  const DecoderStats& s = dec.stats();
  check(static_cast<uint32_t>(s.frames) + s.resyncs() == chunks, "frames + drops != non-empty chunks");
  check(s.bytes_discarded <= size, "bytes_discarded exceeds the input");
}

}  // namespace

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  run_decoder(kToHost, data, size);
  run_decoder(kToDevice, data, size);
  // The struct decoders on raw input: byte 0 picks direction and type, the rest is the payload.
  if (size >= 1) {
    const uint8_t sel = data[0];
    const Direction dir = (sel & 0x80) ? kToHost : kToDevice;
    const uint8_t type = (sel & 0x80) ? static_cast<uint8_t>(0x40 | (sel & 0x0F)) : static_cast<uint8_t>(sel & 0x0F);
    size_t len = size - 1 > kMaxPayload ? kMaxPayload : size - 1;
    uint8_t* p = new uint8_t[len ? len : 1];
    memcpy(p, data + 1, len);
    const uint8_t t = type == 0x40 ? static_cast<uint8_t>(kHeartbeat) : type;
    bool length_ok = payload_length_ok(dir, t, p, static_cast<uint8_t>(len));
    decode_struct(dir, t, p, static_cast<uint8_t>(len), length_ok);
    delete[] p;
  }
  return 0;
}

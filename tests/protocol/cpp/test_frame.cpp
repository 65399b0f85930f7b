// Unit tests of the framing layer against independent reference implementations and SPEC 2.1.
#include <gtest/gtest.h>

#include <cstring>
#include <random>

#include "emass_frame.h"
#include "emass_messages.h"
#include "test_support.h"

using namespace emass;
using emass_test::Bytes;
using emass_test::Got;
using emass_test::feed;
using emass_test::ref_frame;

namespace {

Bytes bytes_of(const char* s) { return Bytes(s, s + std::strlen(s)); }

Bytes encode(uint8_t type, uint16_t seq, const Bytes& payload) {
  uint8_t out[kMaxWire + 16];
  size_t n = encode_frame(type, seq, payload.data(), static_cast<uint8_t>(payload.size()), out, sizeof out);
  return Bytes(out, out + n);
}

Bytes cat(std::initializer_list<Bytes> parts) {
  Bytes all;
  for (const Bytes& p : parts) all.insert(all.end(), p.begin(), p.end());
  return all;
}

// A valid GATE_EVENT payload whose bytes include zeros (so COBS matters).
const Bytes kGate = {0x01, 0x00, 0x10, 0x27, 0x00, 0x00, 0x05, 0x01};

}  // namespace

// ---------------------------------------------------------------- CRC

TEST(Crc, CheckValueOfCrc16Xmodem) {
  Bytes check = bytes_of("123456789");
  EXPECT_EQ(crc16(check.data(), check.size()), 0x31C3);
  EXPECT_EQ(emass_test::ref_crc16_xmodem(check), 0x31C3);
  EXPECT_EQ(crc16(nullptr, 0), 0);
  uint16_t crc = 0;
  for (uint8_t b : check) crc = crc16_update_portable(crc, b);
  EXPECT_EQ(crc, 0x31C3);
}

TEST(Crc, PortableUpdateEqualsBitwiseDefinitionForEveryStateAndByte) {
  // Exhaustive: 2^16 states x 256 bytes against the textbook shift register (the form avr-libc documents
  // for _crc_xmodem_update), so the host and AVR paths can only differ if avr-libc is wrong.
  for (uint32_t state = 0; state < 0x10000; ++state) {
    for (uint32_t b = 0; b < 256; ++b) {
      uint16_t ref = static_cast<uint16_t>(state ^ (b << 8));
      for (int k = 0; k < 8; ++k) ref = (ref & 0x8000) ? static_cast<uint16_t>((ref << 1) ^ 0x1021) : static_cast<uint16_t>(ref << 1);
      uint16_t got = crc16_update_portable(static_cast<uint16_t>(state), static_cast<uint8_t>(b));
      if (got != ref) FAIL() << "state " << state << " byte " << b << ": " << got << " != " << ref;
    }
  }
}

TEST(Crc, HostUpdateIsThePortableOne) {
  for (uint32_t b = 0; b < 256; ++b) EXPECT_EQ(crc16_update(0x1234, static_cast<uint8_t>(b)), crc16_update_portable(0x1234, static_cast<uint8_t>(b)));
}

// ---------------------------------------------------------------- encoder

TEST(Encoder, MatchesReferenceForEveryPayloadLength) {
  std::mt19937 rng(7);
  for (int len = 0; len <= kMaxPayload; ++len) {
    for (int rep = 0; rep < 4; ++rep) {
      Bytes p(len);
      for (auto& b : p) b = static_cast<uint8_t>(rep == 0 ? 0 : rep == 1 ? 0xFF : rng() % 3 == 0 ? 0 : rng());
      uint16_t seq = static_cast<uint16_t>(rng());
      Bytes got = encode(kText, seq, p);
      ASSERT_EQ(got, ref_frame(kText, seq, p)) << "len " << len << " rep " << rep;
      ASSERT_EQ(got.size(), wire_len(static_cast<uint8_t>(len)));
      for (size_t i = 0; i + 1 < got.size(); ++i) ASSERT_NE(got[i], 0) << "0x00 inside a COBS block";
      ASSERT_EQ(got.back(), 0);
    }
  }
  EXPECT_EQ(wire_len(kMaxPayload), kMaxWire);
}

TEST(Encoder, InPlaceInStepsEqualsTheOneShotEncoder) {
  std::mt19937 rng(11);
  for (int len = 0; len <= kMaxPayload; ++len) {
    for (int rep = 0; rep < 4; ++rep) {
      Bytes p(len);
      for (auto& b : p) b = static_cast<uint8_t>(rep == 0 ? 0 : rep == 1 ? 0xFF : rng() % 3 == 0 ? 0 : rng());
      uint16_t seq = static_cast<uint16_t>(rng());
      uint8_t buf[FrameEncoder::kInPlace + kMaxPayload + 4];
      std::memset(buf, 0xCC, sizeof buf);
      std::memcpy(buf + FrameEncoder::kInPlace, p.data(), p.size());
      FrameEncoder e;
      e.begin(buf, kCoilRecord, seq, static_cast<uint8_t>(len));
      const uint8_t step = static_cast<uint8_t>(1 + rng() % 40);
      int steps = 0;
      while (!e.step(step)) ++steps;
      ASSERT_LE(steps, len / step + 1);
      ASSERT_EQ(e.length(), wire_len(static_cast<uint8_t>(len)));
      ASSERT_EQ(Bytes(buf, buf + e.length()), encode(kCoilRecord, seq, p)) << "len " << len << " step " << int(step);
      for (size_t i = FrameEncoder::kInPlace + len; i < sizeof buf; ++i) ASSERT_EQ(buf[i], 0xCC);
    }
  }
}

TEST(Encoder, RefusesOversizePayloadSmallBufferAndNull) {
  uint8_t payload[kMaxPayload + 1] = {0};
  uint8_t out[kMaxWire + 8];
  EXPECT_EQ(encode_frame(kText, 0, payload, kMaxPayload + 1, out, sizeof out), 0u);
  EXPECT_EQ(encode_frame(kText, 0, payload, 10, out, wire_len(10) - 1), 0u);
  EXPECT_EQ(encode_frame(kText, 0, payload, 10, out, wire_len(10)), wire_len(10));
  EXPECT_EQ(encode_frame(kText, 0, payload, 10, nullptr, sizeof out), 0u);
  EXPECT_EQ(encode_frame(kText, 0, nullptr, 10, out, sizeof out), 0u);
  EXPECT_EQ(encode_frame(kArm, 0, nullptr, 0, out, sizeof out), wire_len(0));
}

TEST(Encoder, WritesNothingPastItsLength) {
  uint8_t out[kMaxWire + 32];
  std::memset(out, 0xCC, sizeof out);
  size_t n = encode_frame(kGateEvent, 9, kGate.data(), static_cast<uint8_t>(kGate.size()), out, wire_len(8));
  ASSERT_EQ(n, wire_len(8));
  for (size_t i = n; i < sizeof out; ++i) ASSERT_EQ(out[i], 0xCC);
}

// ---------------------------------------------------------------- decoder

TEST(Decoder, DeliversAFrameOnItsDelimiterOnly) {
  FrameDecoder dec(kToHost);
  Bytes w = encode(kGateEvent, 0xBEEF, kGate);
  for (size_t i = 0; i + 1 < w.size(); ++i) ASSERT_FALSE(dec.push(w[i]));
  ASSERT_TRUE(dec.push(0));
  EXPECT_EQ(dec.type(), kGateEvent);
  EXPECT_EQ(dec.seq(), 0xBEEF);
  EXPECT_EQ(Bytes(dec.payload(), dec.payload() + dec.payload_len()), kGate);
  EXPECT_EQ(dec.stats().frames, 1);
  EXPECT_EQ(dec.stats().resyncs(), 0);
  EXPECT_EQ(dec.last_rejection().reason, kRejectNone);
}

TEST(Decoder, RoundTripsEveryPayloadLengthWithZeros) {
  FrameDecoder dec(kToHost);
  std::mt19937 rng(11);
  Bytes wire;
  std::vector<Got> want;
  for (int len = 1; len <= kMaxPayload; ++len) {
    Bytes p(len);
    for (auto& b : p) b = static_cast<uint8_t>(rng() % 4 == 0 ? 0 : rng());
    uint16_t seq = static_cast<uint16_t>(len * 700);
    Bytes w = encode(kText, seq, p);
    wire.insert(wire.end(), w.begin(), w.end());
    want.push_back(Got{kText, seq, p});
  }
  EXPECT_EQ(feed(dec, wire), want);
  EXPECT_EQ(dec.stats().frames, kMaxPayload);
  EXPECT_EQ(dec.stats().resyncs(), 0);
}

TEST(Decoder, DelimiterRunsAreIgnoredAndNotCounted) {
  FrameDecoder dec(kToHost);
  Bytes w = cat({Bytes(50, 0), encode(kGateEvent, 1, kGate), Bytes(3, 0), encode(kGateEvent, 2, kGate)});
  EXPECT_EQ(feed(dec, w).size(), 2u);
  EXPECT_EQ(dec.stats().resyncs(), 0);
  EXPECT_EQ(dec.stats().bytes_discarded, 0u);
}

TEST(Decoder, SplitAtEveryOffsetGivesTheSameFrame) {
  Bytes w = encode(kGateEvent, 0x1234, kGate);
  for (size_t cut = 0; cut <= w.size(); ++cut) {
    FrameDecoder dec(kToHost);
    std::vector<Got> got = feed(dec, Bytes(w.begin(), w.begin() + cut));
    std::vector<Got> rest = feed(dec, Bytes(w.begin() + cut, w.end()));
    got.insert(got.end(), rest.begin(), rest.end());
    ASSERT_EQ(got.size(), 1u) << "cut " << cut;
    EXPECT_EQ(got[0], (Got{kGateEvent, 0x1234, kGate}));
  }
}

TEST(Decoder, EveryFlippedByteIsDroppedOrSplitAndTheNextFrameRecovered) {
  Bytes good = encode(kGateEvent, 77, kGate);
  Bytes next = encode(kGateEvent, 78, kGate);
  for (size_t pos = 0; pos + 1 < good.size(); ++pos) {
    for (int bit = 0; bit < 8; ++bit) {
      Bytes bad = good;
      bad[pos] ^= static_cast<uint8_t>(1 << bit);
      FrameDecoder dec(kToHost);
      std::vector<Got> got = feed(dec, cat({bad, next}));
      // Single-bit errors never yield the original frame or a CRC-valid impostor (CRC-16 detects every
      // single-bit error; a flip into 0x00 splits the frame into two fragments).
      ASSERT_EQ(got.size(), 1u) << "pos " << pos << " bit " << bit;
      EXPECT_EQ(got[0].seq, 78);
      int fragments = 1;
      if (bad[pos] == 0) fragments = (pos > 0) + (pos + 2 < good.size());
      EXPECT_EQ(dec.stats().resyncs(), fragments) << "pos " << pos << " bit " << bit;
      EXPECT_EQ(dec.stats().bytes_discarded, good.size() - 1 - (bad[pos] == 0 ? 1 : 0));
    }
  }
}

TEST(Decoder, EachErrorKindIncrementsExactlyItsCounter) {
  struct Case {
    const char* what;
    Bytes wire;
    Direction dir;
    uint16_t DecoderStats::*counter;
    uint8_t reason;
  };
  Bytes frame_ok = {1, kGateEvent, 5, 0};
  frame_ok.insert(frame_ok.end(), kGate.begin(), kGate.end());
  auto with_crc = [](Bytes f) {
    uint16_t c = emass_test::ref_crc16_xmodem(f);
    f.push_back(static_cast<uint8_t>(c));
    f.push_back(static_cast<uint8_t>(c >> 8));
    Bytes w = emass_test::ref_cobs_encode(f);
    w.push_back(0);
    return w;
  };
  Bytes bad_crc = ref_frame(kGateEvent, 5, kGate);
  bad_crc[3] ^= 0x40;
  Bytes coil_short = {0, 0, 0, 0, 0, 0, 0x03, 0, 0, 0, 0x10, 0x00};  // 2 coils energised, 1 current
  Bytes run_65 = {0, 1, 0, 0, 0, 0, 0, 40, 25};
  run_65.resize(9 + 65, 3);
  Bytes run_short = {0, 1, 0, 0, 0, 0, 0, 2, 2, 1, 2, 3};  // n1 + n2 = 4, 3 coils follow
  std::vector<Case> cases = {
      {"code byte past the end", {0x05, 1, 2, 0}, kToHost, &DecoderStats::bad_cobs, kRejectBadCobs},
      {"5-byte frame", with_crc({1, kGateEvent, 0}), kToHost, &DecoderStats::too_short, kRejectTooShort},
      {"1 byte", {0x01, 0}, kToHost, &DecoderStats::too_short, kRejectTooShort},
      {"bad crc", bad_crc, kToHost, &DecoderStats::bad_crc, kRejectBadCrc},
      {"version 2", ref_frame(kGateEvent, 5, kGate, 2), kToHost, &DecoderStats::bad_version, kRejectBadVersion},
      {"version 0", ref_frame(kGateEvent, 5, kGate, 0), kToHost, &DecoderStats::bad_version, kRejectBadVersion},
      {"device type sent to device", ref_frame(kGateEvent, 5, kGate), kToDevice, &DecoderStats::unknown_type, kRejectUnknownType},
      {"command sent to host", ref_frame(kArm, 5, {}), kToHost, &DecoderStats::unknown_type, kRejectUnknownType},
      {"reserved type", ref_frame(0x80, 5, {}), kToHost, &DecoderStats::unknown_type, kRejectUnknownType},
      {"type 0", ref_frame(0x00, 5, {}), kToDevice, &DecoderStats::unknown_type, kRejectUnknownType},
      {"unused command id", ref_frame(0x0F, 5, {}), kToDevice, &DecoderStats::unknown_type, kRejectUnknownType},
      {"short gate event", ref_frame(kGateEvent, 5, Bytes(7, 1)), kToHost, &DecoderStats::bad_length, kRejectBadLength},
      {"host heartbeat to host", ref_frame(kHeartbeat, 5, Bytes(4, 1)), kToHost, &DecoderStats::bad_length, kRejectBadLength},
      {"coil state missing a current", ref_frame(kCoilState, 5, coil_short), kToHost, &DecoderStats::bad_length, kRejectBadLength},
      {"run scenario n1+n2 = 65", ref_frame(kRunScenario, 5, run_65), kToDevice, &DecoderStats::bad_length, kRejectBadLength},
      {"run scenario missing a coil", ref_frame(kRunScenario, 5, run_short), kToDevice, &DecoderStats::bad_length, kRejectBadLength},
      {"empty hello", ref_frame(kHello, 5, {}), kToDevice, &DecoderStats::bad_length, kRejectBadLength},
  };
  for (const Case& c : cases) {
    FrameDecoder dec(c.dir);
    uint8_t reason = kRejectNone;
    Rejection last = {};
    for (uint8_t b : c.wire) {
      EXPECT_FALSE(dec.push(b)) << c.what;
      if (dec.last_rejection().reason != kRejectNone) {
        last = dec.last_rejection();
        reason = last.reason;
      }
    }
    EXPECT_EQ(dec.stats().*c.counter, 1) << c.what;
    EXPECT_EQ(dec.stats().resyncs(), 1) << c.what;
    EXPECT_EQ(dec.stats().frames, 0) << c.what;
    EXPECT_EQ(dec.stats().bytes_discarded, c.wire.size() - 1) << c.what;
    EXPECT_EQ(reason, c.reason) << c.what;
    if (reason == kRejectUnknownType || reason == kRejectBadLength) {
      EXPECT_EQ(last.seq, 5) << c.what;
      Bytes chunk(c.wire.begin(), c.wire.end() - 1);
      EXPECT_EQ(last.type, emass_test::ref_cobs_decode(chunk).at(1)) << c.what;
    }
    // and the decoder recovers at once
    Bytes next = c.dir == kToHost ? ref_frame(kGateEvent, 6, kGate) : ref_frame(kArm, 6, {});
    EXPECT_EQ(feed(dec, next).size(), 1u) << c.what;
    EXPECT_EQ(dec.last_rejection().reason, kRejectNone);
  }
}

TEST(Decoder, RejectionReportsTypeAndSeqForNack) {
  FrameDecoder dec(kToDevice);
  Bytes w = ref_frame(0x3E, 0xA1B2, {1, 2, 3});
  for (size_t i = 0; i + 1 < w.size(); ++i) dec.push(w[i]);
  EXPECT_FALSE(dec.push(0));
  EXPECT_EQ(dec.last_rejection().reason, kRejectUnknownType);
  EXPECT_EQ(dec.last_rejection().type, 0x3E);
  EXPECT_EQ(dec.last_rejection().seq, 0xA1B2);
  EXPECT_FALSE(dec.push(0));  // another delimiter: nothing new
  EXPECT_EQ(dec.last_rejection().reason, kRejectNone);
}

TEST(Decoder, LongerPayloadsAreAcceptedForForwardCompatibility) {
  FrameDecoder host(kToHost), device(kToDevice);
  Bytes gate_plus = kGate;
  gate_plus.push_back(0x42);
  EXPECT_EQ(feed(host, ref_frame(kGateEvent, 1, gate_plus)).size(), 1u);
  Bytes coil = {0, 0, 0, 0, 0, 0, 0x01, 0, 0, 0, 0x10, 0x00, 0x99};  // 1 current + 1 extra byte
  EXPECT_EQ(feed(host, ref_frame(kCoilState, 2, coil)).size(), 1u);
  Bytes run = {0, 1, 0, 0, 0, 0, 0, 1, 1, 4, 5, 0xAA};
  EXPECT_EQ(feed(device, ref_frame(kRunScenario, 3, run)).size(), 1u);
  EXPECT_EQ(feed(device, ref_frame(kArm, 4, {7})).size(), 1u);
  EXPECT_EQ(host.stats().resyncs() + device.stats().resyncs(), 0);
}

TEST(Decoder, HeartbeatLayoutDependsOnDirection) {
  FrameDecoder host(kToHost), device(kToDevice);
  EXPECT_EQ(feed(device, ref_frame(kHeartbeat, 1, Bytes(4, 9))).size(), 1u);
  EXPECT_EQ(feed(host, ref_frame(kHeartbeat, 1, Bytes(13, 9))).size(), 1u);
  EXPECT_EQ(feed(host, ref_frame(kHeartbeat, 1, Bytes(12, 9))).size(), 0u);
  EXPECT_EQ(host.stats().bad_length, 1);
}

TEST(Decoder, LargestFrameFitsAndOneMoreEncodedByteIsOversize) {
  FrameDecoder dec(kToHost);
  Bytes p(kMaxPayload, 0x11);
  p[0] = kTextInfo;
  Bytes w = ref_frame(kText, 1, p);
  ASSERT_EQ(w.size(), kMaxWire);
  ASSERT_EQ(feed(dec, w).size(), 1u);
  // 104 non-zero bytes before the delimiter: dropped on the 104th, the rest skipped
  Bytes too_long(kMaxEncoded + 1, 0x22);
  for (size_t i = 0; i < kMaxEncoded; ++i) dec.push(too_long[i]);
  EXPECT_EQ(dec.stats().oversize, 0);
  EXPECT_FALSE(dec.push(too_long.back()));
  EXPECT_EQ(dec.last_rejection().reason, kRejectOversize);
  EXPECT_EQ(dec.stats().oversize, 1);
  EXPECT_FALSE(dec.push(0));
  EXPECT_EQ(dec.stats().oversize, 1);  // the delimiter ends it without a second count
  EXPECT_EQ(dec.stats().bytes_discarded, kMaxEncoded + 1u);
}

TEST(Decoder, OversizeFrameThenValidFrame) {
  FrameDecoder dec(kToHost);
  std::vector<Got> got = feed(dec, cat({Bytes(300, 0x7F), {0}, ref_frame(kGateEvent, 3, kGate)}));
  ASSERT_EQ(got.size(), 1u);
  EXPECT_EQ(got[0].seq, 3);
  EXPECT_EQ(dec.stats().oversize, 1);
  EXPECT_EQ(dec.stats().bytes_discarded, 300u);
  EXPECT_EQ(dec.stats().resyncs(), 1);
}

TEST(Decoder, GarbageNeverCrashesAndEveryChunkIsAccountedFor) {
  // Random bytes (with many zeros and many 0xFF codes) between valid frames: every valid frame that follows
  // a delimiter comes out; every non-empty chunk is exactly one frame or one drop.
  std::mt19937 rng(2024);
  for (int round = 0; round < 200; ++round) {
    FrameDecoder dec(kToHost);
    Bytes wire;
    std::vector<Got> want;
    for (int k = 0; k < 10; ++k) {
      size_t n = rng() % 300;
      for (size_t i = 0; i < n; ++i) {
        uint32_t r = rng() % 10;
        wire.push_back(static_cast<uint8_t>(r == 0 ? 0 : r == 1 ? 0xFF : rng()));
      }
      wire.push_back(0);
      uint16_t seq = static_cast<uint16_t>(round * 16 + k);
      Bytes w = ref_frame(kGateEvent, seq, kGate);
      wire.insert(wire.end(), w.begin(), w.end());
      want.push_back(Got{kGateEvent, seq, kGate});
    }
    // Count non-empty chunks independently (an over-long chunk is one oversize drop).
    uint32_t chunks = 0, run = 0;
    for (uint8_t b : wire) {
      if (b == 0) {
        chunks += run > 0;
        run = 0;
      } else {
        ++run;
      }
    }
    std::vector<Got> got = feed(dec, wire, static_cast<uint32_t>(round + 1));
    // Garbage may by chance contain a CRC-valid frame; the valid ones we sent must all be there, in order.
    size_t j = 0;
    for (const Got& g : got)
      if (j < want.size() && g == want[j]) ++j;
    EXPECT_EQ(j, want.size()) << "round " << round;
    EXPECT_EQ(static_cast<uint32_t>(dec.stats().frames) + dec.stats().resyncs(), chunks) << "round " << round;
    EXPECT_LE(dec.stats().bytes_discarded, wire.size());
  }
}

TEST(Decoder, StateIsSmall) {
  // 102-byte frame buffer + 5 bytes of state + stats (20); host alignment adds padding before the stats.
  std::printf("sizeof(FrameDecoder) = %zu bytes on this host\n", sizeof(FrameDecoder));
  EXPECT_LE(sizeof(FrameDecoder), 128u);
}

TEST(Decoder, ResetForgetsPartialFrameAndStats) {
  FrameDecoder dec(kToDevice);
  Bytes w = ref_frame(kArm, 1, {});
  dec.push(0x05);
  dec.push(0x33);
  dec.push(0);
  EXPECT_EQ(dec.stats().bad_cobs, 1);
  dec.push(0x09);
  dec.reset();
  EXPECT_EQ(dec.stats().resyncs(), 0);
  EXPECT_EQ(dec.direction(), kToDevice);
  EXPECT_EQ(feed(dec, w).size(), 1u);
}

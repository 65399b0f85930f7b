// The shared vectors of protocol/vectors/ (generated from the Python implementation): the C++ encoder and
// decoder must give byte-identical frames and identical statistics.
#include <gtest/gtest.h>

#include <map>
#include <set>
#include <stdexcept>

#include "emass_frame.h"
#include "emass_messages.h"
#include "test_codecs.h"
#include "test_support.h"

using namespace emass;
using emass_test::Bytes;
using emass_test::Got;
using emass_test::from_hex;
using emass_test::to_hex;

namespace {

Direction parse_direction(const std::string& s) {
  if (s == "to_host") return kToHost;
  if (s == "to_device") return kToDevice;
  throw std::runtime_error("bad direction '" + s + "'");
}

const json::Value& messages() {
  static const json::Value v = emass_test::load_vectors("messages.json");
  return v;
}
const json::Value& streams() {
  static const json::Value v = emass_test::load_vectors("streams.json");
  return v;
}

std::string label(const json::Value& vec, size_t i) {
  return "messages[" + std::to_string(i) + "] " + vec["name"].str() + " " + vec["direction"].str() + " seq " +
         vec["seq"].text;
}

}  // namespace

TEST(Vectors, HeaderMatchesTheCppConstants) {
  EXPECT_EQ(messages()["protocol_version"].as_int(), kProtocolVersion);
  EXPECT_EQ(messages()["max_payload"].as_int(), kMaxPayload);
}

TEST(Vectors, EveryMessageTypeHasVectorsAndCppHandlingAndViceVersa) {
  std::map<std::pair<std::string, int>, int> count;  // (name, direction) -> vectors
  std::set<int> types[2];
  const json::Value& list = messages()["messages"];
  for (size_t i = 0; i < list.size(); ++i) {
    Direction d = parse_direction(list[i]["direction"].str());
    ++count[{list[i]["name"].str(), d}];
    types[d].insert(static_cast<int>(list[i]["type"].as_int()));
  }
  for (const auto& kv : count) {
    EXPECT_NE(emass_test::find_codec(kv.first.first, static_cast<Direction>(kv.first.second)), nullptr)
        << kv.first.first << " " << emass_test::direction_name(static_cast<Direction>(kv.first.second))
        << " has vectors but no C++ struct/codec";
  }
  for (const emass_test::Codec& c : emass_test::codecs()) {
    auto it = count.find({c.name, c.direction});
    ASSERT_NE(it, count.end()) << c.name << " " << emass_test::direction_name(c.direction) << " has no vector";
    EXPECT_GE(it->second, 2) << c.name << ": edge values need several vectors";
    EXPECT_TRUE(is_known_type(c.direction, c.type)) << c.name;
  }
  // The decoder's type tables know exactly the types that have vectors in that direction.
  for (int d = 0; d < 2; ++d) {
    for (int t = 0; t < 256; ++t) {
      EXPECT_EQ(is_known_type(static_cast<Direction>(d), static_cast<uint8_t>(t)), types[d].count(t) == 1)
          << "type 0x" << std::hex << t << " " << emass_test::direction_name(static_cast<Direction>(d));
    }
  }
  EXPECT_EQ(count.size(), emass_test::codecs().size());
}

TEST(Vectors, EncodeFieldsGivesThePayloadAndFrameBytes) {
  const json::Value& list = messages()["messages"];
  ASSERT_GT(list.size(), 0u);
  for (size_t i = 0; i < list.size(); ++i) {
    const json::Value& v = list[i];
    const emass_test::Codec* c = emass_test::find_codec(v["name"].str(), parse_direction(v["direction"].str()));
    if (!c) continue;  // reported by the coverage test
    SCOPED_TRACE(label(v, i));
    EXPECT_EQ(v["type"].as_int(), c->type);
    Bytes payload;
    try {
      payload = c->encode(v["fields"]);
    } catch (const std::exception& e) {
      ADD_FAILURE() << e.what();
      continue;
    }
    EXPECT_EQ(to_hex(payload), v["payload_hex"].str());
    uint8_t out[kMaxWire];
    size_t n = encode_frame(c->type, static_cast<uint16_t>(v["seq"].as_int()), payload.data(),
                            static_cast<uint8_t>(payload.size()), out, sizeof out);
    EXPECT_EQ(to_hex(Bytes(out, out + n)), v["frame_hex"].str());
  }
}

TEST(Vectors, DecodeFrameGivesTheFields) {
  const json::Value& list = messages()["messages"];
  for (size_t i = 0; i < list.size(); ++i) {
    const json::Value& v = list[i];
    Direction dir = parse_direction(v["direction"].str());
    const emass_test::Codec* c = emass_test::find_codec(v["name"].str(), dir);
    if (!c) continue;
    SCOPED_TRACE(label(v, i));
    FrameDecoder dec(dir);
    Bytes wire = from_hex(v["frame_hex"].str());
    std::vector<Got> got = emass_test::feed(dec, wire);
    ASSERT_EQ(got.size(), 1u) << emass_test::describe(dec.stats());
    EXPECT_EQ(got[0].type, v["type"].as_int());
    EXPECT_EQ(got[0].seq, v["seq"].as_int());
    EXPECT_EQ(to_hex(got[0].payload), v["payload_hex"].str());
    EXPECT_EQ(dec.stats().resyncs(), 0);
    EXPECT_EQ(c->check_decode(got[0].payload, v["fields"]), "");
    // The other direction's decoder either knows the type too (HEARTBEAT, other layout) or drops it.
    FrameDecoder other(dir == kToHost ? kToDevice : kToHost);
    std::vector<Got> other_got = emass_test::feed(other, wire);
    if (c->type != kHeartbeat) {
      EXPECT_EQ(other_got.size(), 0u);
      EXPECT_EQ(other.stats().unknown_type, 1);
    }
  }
}

TEST(Vectors, StreamsGiveTheExpectedFramesAndStats) {
  const json::Value& list = streams()["streams"];
  ASSERT_GT(list.size(), 0u);
  const char* keys[] = {"frames", "bad_cobs", "too_short", "bad_crc", "bad_version",
                        "unknown_type", "bad_length", "oversize", "bytes_discarded"};
  for (size_t i = 0; i < list.size(); ++i) {
    const json::Value& s = list[i];
    SCOPED_TRACE("stream " + s["name"].str());
    Bytes wire = from_hex(s["wire_hex"].str());
    std::vector<Got> want;
    const json::Value& ef = s["expect_frames"];
    for (size_t k = 0; k < ef.size(); ++k)
      want.push_back(Got{static_cast<uint8_t>(ef[k]["type"].as_int()), static_cast<uint16_t>(ef[k]["seq"].as_int()),
                         from_hex(ef[k]["payload_hex"].str())});
    const json::Value& es = s["expect_stats"];
    for (const auto& kv : es.members) {
      bool known = false;
      for (const char* k : keys) known = known || kv.first == k;
      EXPECT_TRUE(known) << "expect_stats has '" << kv.first << "', which the C++ DecoderStats lacks";
    }
    for (uint32_t chunk_seed = 0; chunk_seed < 4; ++chunk_seed) {  // 0: byte by byte, then random chunks
      FrameDecoder dec(parse_direction(s["direction"].str()));
      std::vector<Got> got = emass_test::feed(dec, wire, chunk_seed);
      ASSERT_EQ(got.size(), want.size()) << "chunk seed " << chunk_seed;
      for (size_t k = 0; k < want.size(); ++k)
        EXPECT_EQ(got[k], want[k]) << emass_test::describe(got[k]) << " != " << emass_test::describe(want[k]);
      const DecoderStats& st = dec.stats();
      const uint32_t values[] = {st.frames, st.bad_cobs, st.too_short, st.bad_crc, st.bad_version,
                                 st.unknown_type, st.bad_length, st.oversize, st.bytes_discarded};
      for (size_t k = 0; k < 9; ++k) {
        EXPECT_EQ(values[k], es[keys[k]].as_int()) << keys[k] << "; C++ stats " << emass_test::describe(st);
      }
    }
  }
}

TEST(Vectors, StreamsCoverTheRequiredCases) {
  // Each error counter is exercised by some stream, and the stream set is not trivially small.
  const json::Value& list = streams()["streams"];
  std::set<std::string> nonzero;
  for (size_t i = 0; i < list.size(); ++i)
    for (const auto& kv : list[i]["expect_stats"].members)
      if (kv.second.as_int() > 0) nonzero.insert(kv.first);
  for (const char* k : {"frames", "bad_cobs", "too_short", "bad_crc", "bad_version", "unknown_type", "bad_length",
                        "oversize", "bytes_discarded"})
    EXPECT_TRUE(nonzero.count(k)) << "no stream exercises " << k;
  EXPECT_GE(list.size(), 10u);
}

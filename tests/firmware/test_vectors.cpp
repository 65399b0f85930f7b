// The shared protocol vectors (protocol/vectors/*.json) fed to the firmware: every to-device command vector
// gets exactly one ACK or NACK carrying its seq and type, HEARTBEAT none; the to-device invalid streams leave
// the device's receive counters exactly as the vectors expect, and it never switches a coil on.
#include <gtest/gtest.h>

#include <string>

#include "fw_test_support.h"
#include "json_reader.h"

using namespace emass;
using namespace emass::fw;

namespace {
std::string vectors_dir() { return EMASS_VECTORS_DIR; }
}  // namespace

TEST(Vectors, EveryToDeviceCommandGetsExactlyOneReply) {
  json::Value doc = json::parse_file(vectors_dir() + "/messages.json");
  const json::Value& msgs = doc["messages"];
  int checked = 0;
  for (size_t i = 0; i < msgs.size(); ++i) {
    const json::Value& m = msgs[i];
    if (m["direction"].str() != "to_device") continue;
    for (bool armed : {false, true}) {
      fwtest::RecordingHal hal;
      Device dev(hal);
      uint32_t now = 5000;
      dev.begin(fwtest::default_config(), now);
      if (armed) fwtest::feed(dev, fwtest::frame(kArm, 54321), now);
      hal.take_frames();
      uint8_t type = static_cast<uint8_t>(m["type"].as_int());
      uint16_t seq = static_cast<uint16_t>(m["seq"].as_int());
      fwtest::feed(dev, fwtest::from_hex(m["frame_hex"].str()), now);
      for (int k = 0; k < 50; ++k) dev.poll(now += 100);
      std::vector<fwtest::Frame> out = hal.take_frames();
      int count = 0;
      int code = fwtest::reply_of(out, seq, type, &count);
      if (type == kHeartbeat) {
        EXPECT_EQ(count, 0) << m["name"].str();
      } else {
        EXPECT_EQ(count, 1) << m["name"].str() << " seq " << seq << " armed " << armed;
        EXPECT_GE(code, 0);
        if (code == 0) {
          // the reply comes before any data the command produced
          ASSERT_FALSE(out.empty());
          size_t first_data = out.size();
          for (size_t j = 0; j < out.size(); ++j) {
            if (out[j].type == kHelloReply || out[j].type == kParamValue || out[j].type == kScenarioStatus) {
              first_data = j;
              break;
            }
          }
          for (size_t j = first_data; j < out.size(); ++j) EXPECT_NE(out[j].type, kAck);
        }
      }
      // nothing in a single command vector may leave more coils on than the supply limit
      EXPECT_LE(hal.max_coils_seen, 4u);
      ++checked;
    }
  }
  EXPECT_GE(checked, 2 * 13);  // every command type has at least one vector
}

TEST(Vectors, InvalidToDeviceStreamsAreCountedAsTheVectorsSay) {
  json::Value doc = json::parse_file(vectors_dir() + "/streams.json");
  const json::Value& streams = doc["streams"];
  int checked = 0;
  for (size_t i = 0; i < streams.size(); ++i) {
    const json::Value& s = streams[i];
    if (s["direction"].str() != "to_device") continue;
    fwtest::RecordingHal hal;
    Device dev(hal);
    uint32_t now = 1000;
    dev.begin(fwtest::default_config(), now);
    fwtest::feed(dev, fwtest::frame(kArm, 65000), now);
    fwtest::feed(dev, fwtest::from_hex(s["wire_hex"].str()), now);
    // read the counters back through the device HEARTBEAT, as a host would
    hal.take_frames();
    std::vector<fwtest::Frame> out;
    for (int k = 0; k < 3000 && fwtest::of_type(out, kHeartbeat).empty(); ++k) {
      dev.poll(now += 100);
      std::vector<fwtest::Frame> f = hal.take_frames();
      out.insert(out.end(), f.begin(), f.end());
    }
    std::vector<fwtest::Frame> hb = fwtest::of_type(out, kHeartbeat);
    ASSERT_FALSE(hb.empty()) << s["name"].str();
    DeviceHeartbeat h;
    ASSERT_TRUE(h.decode(hb[0].payload.data(), static_cast<uint8_t>(hb[0].payload.size())));
    const json::Value& st = s["expect_stats"];
    int64_t dropped = st["bad_cobs"].as_int() + st["too_short"].as_int() + st["bad_crc"].as_int() +
                      st["bad_version"].as_int() + st["unknown_type"].as_int() + st["bad_length"].as_int() +
                      st["oversize"].as_int();
    EXPECT_EQ(h.rx_frames, 1 + st["frames"].as_int()) << s["name"].str();  // + our ARM
    EXPECT_EQ(h.rx_errors, dropped) << s["name"].str();
    // no coil unless a delivered command legitimately started a scenario (the default law drives at once)
    bool drives = false;
    const json::Value& ef = s["expect_frames"];
    for (size_t k = 0; k < ef.size(); ++k) drives = drives || ef[k]["type"].as_int() == kRunScenario;
    if (!drives) {
      EXPECT_EQ(hal.coils, 0u) << s["name"].str();
    }
    ++checked;
  }
  EXPECT_GT(checked, 0);
}

// The firmware's per-byte CRC (crc16_step, used by the frame encoder and the decoder's running CRC) against
// the reference update on every (crc, byte) pair. On the AVR it is inline assembly, which the decoder's
// shared vectors check on the target (tests/protocol/cpp/avr_probe.cpp).
TEST(FirmwareCrc, StepEqualsPortableUpdateOnAllInputs) {
  uint32_t mismatches = 0;
  for (uint32_t crc = 0; crc < 0x10000u; ++crc) {
    for (uint32_t b = 0; b < 0x100u; ++b) {
      uint16_t c = static_cast<uint16_t>(crc);
      uint8_t x = static_cast<uint8_t>(b);
      if (emass::crc16_step(c, x) != emass::crc16_update_portable(c, x)) ++mismatches;
    }
  }
  EXPECT_EQ(mismatches, 0u);
}

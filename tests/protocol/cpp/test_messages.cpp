// Unit tests of the message structs: byte layout, edge values, short and long payloads, bad counts.
#include <gtest/gtest.h>

#include <cmath>
#include <cstring>
#include <limits>

#include "emass_messages.h"
#include "test_support.h"

using namespace emass;
using emass_test::Bytes;

namespace {

template <class M>
Bytes enc(const M& m) {
  uint8_t out[kMaxPayload];
  uint8_t n = m.encode(out, sizeof out);
  return Bytes(out, out + n);
}

// decode() accepts exactly len >= the encoded length (plus trailing bytes), rejects every shorter length.
template <class M>
void expect_length_rules(const M& m) {
  Bytes p = enc(m);
  ASSERT_FALSE(p.empty());
  for (size_t len = 0; len < p.size(); ++len) {
    M d;
    EXPECT_FALSE(d.decode(p.data(), static_cast<uint8_t>(len))) << "type " << int(M::kType) << " len " << len;
  }
  Bytes longer = p;
  longer.insert(longer.end(), 5, 0xAB);
  M d;
  ASSERT_TRUE(d.decode(longer.data(), static_cast<uint8_t>(longer.size())));
  EXPECT_EQ(enc(d), p);
  uint8_t small[kMaxPayload];
  EXPECT_EQ(m.encode(small, static_cast<uint8_t>(p.size() - 1)), 0);
}

}  // namespace

TEST(Messages, GateEventLayoutIsLittleEndian) {
  GateEvent g;
  g.counter = 0x0102;
  g.device_time_us = 0x03040506;
  g.gate = 31;
  g.blocked = 1;
  EXPECT_EQ(enc(g), (Bytes{0x02, 0x01, 0x06, 0x05, 0x04, 0x03, 31, 1}));
  expect_length_rules(g);
}

TEST(Messages, FloatsAreBinary32LittleEndian) {
  SetParam s;
  s.param = kParamIMaxA;
  s.value = 10.0f;  // 0x41200000
  EXPECT_EQ(enc(s), (Bytes{1, 0x00, 0x00, 0x20, 0x41}));
  ParamValue v;
  v.param = kParamDeadBandDeg;
  v.value = -1.25f;  // 0xBFA00000
  EXPECT_EQ(enc(v), (Bytes{2, 0x00, 0x00, 0xA0, 0xBF}));
  const float specials[] = {0.0f, -0.0f, std::numeric_limits<float>::max(), std::numeric_limits<float>::denorm_min(),
                            std::numeric_limits<float>::infinity(), std::numeric_limits<float>::quiet_NaN()};
  for (float f : specials) {
    v.value = f;
    Bytes p = enc(v);
    ParamValue d;
    ASSERT_TRUE(d.decode(p.data(), static_cast<uint8_t>(p.size())));
    uint32_t a, b;
    std::memcpy(&a, &f, 4);
    std::memcpy(&b, &d.value, 4);
    EXPECT_EQ(a, b);
  }
  expect_length_rules(s);
}

TEST(Messages, SignedFieldsKeepTheirSign) {
  SetCoil c;
  c.coil = 7;
  c.current_ma = -32768;
  c.max_on_ms = 65535;
  EXPECT_EQ(enc(c), (Bytes{7, 0x00, 0x80, 0xFF, 0xFF}));
  StepMagnet s;
  s.magnet = 1;
  s.steps = -128;
  EXPECT_EQ(enc(s), (Bytes{1, 0x80}));
  TiltSample t;
  t.counter = 0;
  t.device_time_us = 0;
  t.roll_cdeg = -1;
  t.pitch_cdeg = 32767;
  EXPECT_EQ(enc(t), (Bytes{0, 0, 0, 0, 0, 0, 0xFF, 0xFF, 0xFF, 0x7F}));
  expect_length_rules(c);
  expect_length_rules(s);
  expect_length_rules(t);
}

TEST(Messages, CoilStateCarriesOneCurrentPerEnergisedCoil) {
  CoilState c;
  c.counter = 1;
  c.device_time_us = 2;
  c.energised = (1u << 3) | (1u << 31);
  c.current_ma[0] = 1500;
  c.current_ma[1] = -200;
  Bytes p = enc(c);
  ASSERT_EQ(p.size(), 14u);
  EXPECT_EQ(p[10], 0xDC);  // 1500 = 0x05DC
  EXPECT_EQ(p[11], 0x05);
  EXPECT_EQ(c.current_of(3), 1500);
  EXPECT_EQ(c.current_of(31), -200);
  EXPECT_EQ(c.current_of(4), 0);
  EXPECT_EQ(c.current_of(200), 0);
  expect_length_rules(c);
  c.energised = 0xFFFFFFFF;
  for (int i = 0; i < 32; ++i) c.current_ma[i] = static_cast<int16_t>(i * 100);
  EXPECT_EQ(enc(c).size(), 10u + 64u);
  expect_length_rules(c);
  c.energised = 0;
  EXPECT_EQ(enc(c).size(), 10u);
}

TEST(Messages, RunScenarioCoilListsFollowTheFixedPart) {
  RunScenario r;
  std::memset(&r, 0, sizeof r);
  r.scenario = kScenarioCustom;
  r.law = kLawEq13;
  r.flags = kRunIdealSensing;
  r.target1_cdeg = 15750;
  r.target2_cdeg = 20250;
  r.n1 = 2;
  r.n2 = 1;
  r.coils[0] = 9;
  r.coils[1] = 10;
  r.coils[2] = 23;
  EXPECT_EQ(enc(r), (Bytes{0, 13, 1, 0x86, 0x3D, 0x1A, 0x4F, 2, 1, 9, 10, 23}));
  EXPECT_EQ(r.coils2()[0], 23);
  expect_length_rules(r);
  r.n1 = 64;
  r.n2 = 0;
  EXPECT_EQ(enc(r).size(), 9u + 64u);
  expect_length_rules(r);
  r.n2 = 1;  // 65 coils: refused both ways
  EXPECT_EQ(enc(r).size(), 0u);
  Bytes p(9 + 65, 0);
  p[7] = 64;
  p[8] = 1;
  RunScenario d;
  EXPECT_FALSE(d.decode(p.data(), static_cast<uint8_t>(p.size())));
  p[7] = 255;
  p[8] = 255;
  EXPECT_FALSE(d.decode(p.data(), static_cast<uint8_t>(p.size())));
}

TEST(Messages, TextIsTheRestOfThePayload) {
  Text t;
  t.set(kTextWarning, "coil 7 hot");
  EXPECT_EQ(enc(t), (Bytes{2, 'c', 'o', 'i', 'l', ' ', '7', ' ', 'h', 'o', 't'}));
  std::string longest(200, 'x');
  t.set(kTextError, longest.c_str());
  EXPECT_EQ(t.text_len, kMaxText);
  EXPECT_EQ(enc(t).size(), static_cast<size_t>(kMaxPayload));
  t.set(kTextInfo, "");
  EXPECT_EQ(enc(t), (Bytes{1}));
  Text d;
  Bytes one = {3};
  ASSERT_TRUE(d.decode(one.data(), 1));
  EXPECT_EQ(d.text_len, 0);
  EXPECT_FALSE(d.decode(one.data(), 0));
  t.text_len = kMaxText + 1;  // corrupted length: refused, nothing written past the struct
  EXPECT_EQ(enc(t).size(), 0u);
}

TEST(Messages, FixedLayoutsHaveTheirSpecLength) {
  EXPECT_EQ(enc(Hello{1}).size(), 1u);
  EXPECT_EQ(enc(HostHeartbeat{0xFFFFFFFF}).size(), 4u);
  EXPECT_EQ(enc(GetParam{kParamAll}).size(), 1u);
  EXPECT_EQ(enc(SetEstimate{35999, 0}).size(), 4u);
  DeviceHeartbeat hb = {0xFFFFFFFF, kDeviceEstop, 0x01FF, 1, 2, 3};
  EXPECT_EQ(enc(hb).size(), 13u);
  HelloReply hr = {1, 0, 1, 2, 3, {0xDE, 0xAD, 0xBE, 0xEF, 0, 1, 2, 3}, kBoardMega2560, 32, 32,
                   kCapImu | kCapSerial1, 123456, kMaxPayload};
  Bytes p = enc(hr);
  ASSERT_EQ(p.size(), 23u);
  EXPECT_EQ(p[5], 0xDE);
  EXPECT_EQ(p[13], kBoardMega2560);
  EXPECT_EQ(p[16], kCapImu | kCapSerial1);
  EXPECT_EQ(p[22], kMaxPayload);
  expect_length_rules(hr);
  expect_length_rules(hb);
  EXPECT_EQ(enc(Ack{0xFFFF, kSetCoil}).size(), 3u);
  EXPECT_EQ(enc(Nack{0, kArm, kErrFaultActive}).size(), 4u);
  ScenarioStatus ss = {1, kScenarioMotor1, kLawEq13, kScenarioSettled, kResultOk, 100, 2, 15750, 20250};
  EXPECT_EQ(enc(ss).size(), 17u);
  expect_length_rules(ss);
  MagnetState ms = {1, 2, 9000, -10, 27000, 10, kMagnet1Valid | kMagnet2Valid};
  EXPECT_EQ(enc(ms).size(), 15u);
  expect_length_rules(ms);
  Fault f = {5, kFaultWatchdog, 0};
  EXPECT_EQ(enc(f).size(), 6u);
  expect_length_rules(f);
  EXPECT_EQ(fault_bit(kFaultWatchdog), 1);
  EXPECT_EQ(fault_bit(kFaultReset), 1 << 8);
  EXPECT_EQ(fault_bit(0), 0);
}

TEST(Messages, EncodeMessageFramesTheStruct) {
  GateEvent g = {1, 2, 3, 1};
  uint8_t out[kMaxWire];
  size_t n = encode_message(g, 42, out, sizeof out);
  ASSERT_EQ(n, wire_len(GateEvent::kLen));
  EXPECT_EQ(Bytes(out, out + n), emass_test::ref_frame(kGateEvent, 42, enc(g)));
  EXPECT_EQ(encode_message(g, 42, out, n - 1), 0u);
}

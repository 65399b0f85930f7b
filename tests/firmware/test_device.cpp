// Command handling, states, safety and streams of the Device, through real frames (encoded and decoded by the
// protocol library exactly as on the wire).
#include <gtest/gtest.h>

#include <cstring>

#include "emass_bytes.h"
#include "fw_test_support.h"

using namespace emass;
using namespace emass::fw;
using fwtest::Frame;

namespace {

class DeviceTest : public ::testing::Test {
 protected:
  void SetUp() override {
    dev.begin(fwtest::default_config(), now);
    boot = hal.take_frames();
  }
  // Sends one command and returns every frame the device produced in response.
  std::vector<Frame> send(uint8_t type, const std::vector<uint8_t>& payload = {}, uint16_t s = 0) {
    last_seq = s ? s : seq++;
    fwtest::feed(dev, fwtest::frame(type, last_seq, payload), now);
    return hal.take_frames();
  }
  template <class M>
  std::vector<Frame> send_msg(const M& m) {
    uint8_t p[kMaxPayload];
    uint8_t n = m.encode(p, sizeof p);
    return send(M::kType, std::vector<uint8_t>(p, p + n));
  }
  // Reply code of a command: 0 ACK, >0 NACK error, -1 none.
  int cmd(uint8_t type, const std::vector<uint8_t>& payload = {}) {
    last = send(type, payload);
    return fwtest::reply_of(last, last_seq, type);
  }
  template <class M>
  int cmd_msg(const M& m) {
    last = send_msg(m);
    return fwtest::reply_of(last, last_seq, M::kType);
  }
  // Advances time in 100 us loop iterations, with host heartbeats every 100 ms if asked.
  void run_for(uint32_t us, bool heartbeats) {
    uint32_t end = now + us;
    uint32_t next_hb = now + 100000;
    while (static_cast<int32_t>(end - now) > 0) {
      now += 100;
      if (heartbeats && static_cast<int32_t>(now - next_hb) >= 0) {
        HostHeartbeat h;
        h.host_time_ms = now / 1000;
        for (uint8_t b : fwtest::msg_frame(h, 60000)) dev.on_byte(0, b, now);
        next_hb += 100000;
      }
      dev.poll(now);
      std::vector<Frame> f = hal.take_frames();
      streamed.insert(streamed.end(), f.begin(), f.end());
    }
  }
  static SetCoil coil(uint8_t c, int16_t ma, uint16_t max_on_ms = 0) {
    SetCoil m;
    m.coil = c;
    m.current_ma = ma;
    m.max_on_ms = max_on_ms;
    return m;
  }
  static SetParam param(uint8_t id, float v) {
    SetParam m;
    m.param = id;
    m.value = v;
    return m;
  }
  static RunScenario scenario(uint8_t id, uint8_t law = 0) {
    RunScenario r;
    memset(&r, 0, sizeof r);
    r.scenario = id;
    r.law = law;
    return r;
  }

  fwtest::RecordingHal hal;
  Device dev{hal};
  uint32_t now = 1000;
  uint16_t seq = 1;
  uint16_t last_seq = 0;
  std::vector<Frame> boot, last, streamed;
};

}  // namespace

TEST_F(DeviceTest, BootIsDisarmedWithCoilsOffAndReportsTheResetCause) {
  EXPECT_EQ(dev.state(), kDeviceIdle);
  EXPECT_EQ(hal.coils, 0u);
  ASSERT_FALSE(hal.coil_history.empty());
  EXPECT_EQ(hal.coil_history.front(), 0u);
  std::vector<Frame> f = fwtest::of_type(boot, kFault);
  ASSERT_EQ(f.size(), 1u);
  Fault fault;
  ASSERT_TRUE(fault.decode(f[0].payload.data(), static_cast<uint8_t>(f[0].payload.size())));
  EXPECT_EQ(fault.code, kFaultReset);
  EXPECT_EQ(fault.detail, kResetPowerOn);
  EXPECT_EQ(dev.faults(), 0);  // RESET is reported, not latched
}

TEST_F(DeviceTest, HelloIsAckedThenAnsweredWithTheBoardsIdentity) {
  Hello h;
  h.host_protocol = 1;
  std::vector<Frame> f = send_msg(h);
  ASSERT_GE(f.size(), 2u);
  EXPECT_EQ(f[0].type, kAck);  // ACK before the data the command produces (SPEC 4)
  std::vector<Frame> r = fwtest::of_type(f, kHelloReply);
  ASSERT_EQ(r.size(), 1u);
  HelloReply hr;
  ASSERT_TRUE(hr.decode(r[0].payload.data(), static_cast<uint8_t>(r[0].payload.size())));
  EXPECT_EQ(hr.protocol, 1);
  EXPECT_EQ(hr.board, kBoardMega2560);
  EXPECT_EQ(hr.coil_count, 32);
  EXPECT_EQ(hr.gate_count, 32);
  EXPECT_EQ(hr.max_payload, 96);
  EXPECT_EQ(hr.fw_major, kFwMajor);
  EXPECT_EQ(hr.fw_minor, kFwMinor);
  const uint8_t hash[8] = {0x01, 0x23, 0x45, 0x67, 0x89, 0xab, 0xcd, 0xef};
  EXPECT_EQ(memcmp(hr.build_hash, hash, 8), 0);
  EXPECT_EQ(hr.capabilities & kCapImu, 0);  // no IMU found
  EXPECT_NE(hr.capabilities & kCapHwWatchdog, 0);
  EXPECT_EQ(hr.capabilities & kCapBidirectional, 0);
  EXPECT_EQ(hr.device_time_us, now);
}

TEST_F(DeviceTest, NoCoilWithoutArm) {
  EXPECT_EQ(cmd_msg(coil(5, 2000)), kErrNotArmed);
  EXPECT_EQ(hal.coils, 0u);
  EXPECT_EQ(cmd(kArm), 0);
  EXPECT_EQ(dev.state(), kDeviceArmed);
  uint32_t on_us = now;
  EXPECT_EQ(cmd_msg(coil(5, 2000)), 0);
  EXPECT_EQ(hal.coils, 1u << 5);
  // the change is in the coil record (sent once it is 20 ms old), with its instant and set-point, and the
  // periodic COIL_STATE (10 Hz) shows it
  run_for(150000, true);
  std::vector<Frame> rec = fwtest::of_type(streamed, kCoilRecord);
  ASSERT_FALSE(rec.empty());
  CoilRecordReader r;
  ASSERT_TRUE(r.begin(rec.back().payload.data(), static_cast<uint8_t>(rec.back().payload.size())));
  CoilRecordTransition t;
  ASSERT_TRUE(r.next(&t));
  EXPECT_EQ(t.energised, 1u << 5);
  EXPECT_EQ(t.time_us, on_us);
  EXPECT_EQ(t.current_of(5), 2000);
  std::vector<Frame> cs = fwtest::of_type(streamed, kCoilState);
  ASSERT_FALSE(cs.empty());
  CoilState c;
  ASSERT_TRUE(c.decode(cs.back().payload.data(), static_cast<uint8_t>(cs.back().payload.size())));
  EXPECT_EQ(c.energised, 1u << 5);
  EXPECT_EQ(c.current_ma[0], 2000);
  EXPECT_EQ(cmd_msg(coil(5, 0)), 0);
  EXPECT_EQ(hal.coils, 0u);
}

TEST_F(DeviceTest, SetCoilIsRefusedWithAReasonAndNothingIsClamped) {
  ASSERT_EQ(cmd(kArm), 0);
  EXPECT_EQ(cmd_msg(coil(32, 1000)), kErrOutOfRange);
  EXPECT_EQ(cmd_msg(coil(3, -1000)), kErrOutOfRange);  // no H-bridge on this board
  EXPECT_EQ(cmd_msg(coil(3, 10001)), kErrOutOfRange);  // above I_MAX_A
  EXPECT_EQ(cmd_msg(coil(3, 1000, 5001)), kErrOutOfRange);  // above COIL_MAX_ON_S
  EXPECT_EQ(hal.coils, 0u);
  EXPECT_EQ(cmd(kSetCoil, {1, 2, 3}), kErrBadLength);
  for (uint8_t c = 0; c < 4; ++c) ASSERT_EQ(cmd_msg(coil(c, 1000)), 0);
  EXPECT_EQ(cmd_msg(coil(10, 1000)), kErrLimit);  // MAX_COILS_ON = 4
  EXPECT_EQ(hal.coils, 0x0Fu);
  EXPECT_EQ(cmd_msg(coil(2, 500)), 0);  // a new set-point for a coil already on is fine
}

TEST_F(DeviceTest, DisarmEstopAndClearFaultsSwitchEverythingOffFirst) {
  ASSERT_EQ(cmd(kArm), 0);
  ASSERT_EQ(cmd_msg(coil(1, 1000)), 0);
  EXPECT_EQ(cmd(kDisarm), 0);
  EXPECT_EQ(hal.coils, 0u);
  EXPECT_EQ(dev.state(), kDeviceIdle);
  ASSERT_EQ(cmd(kArm), 0);
  ASSERT_EQ(cmd_msg(coil(1, 1000)), 0);
  EXPECT_EQ(cmd(kEstop), 0);
  EXPECT_EQ(hal.coils, 0u);
  EXPECT_EQ(dev.state(), kDeviceEstop);
  EXPECT_EQ(cmd(kArm), kErrBadState);  // only DISARM leaves ESTOP
  EXPECT_EQ(cmd(kClearFaults), 0);
  EXPECT_EQ(dev.state(), kDeviceEstop);
  EXPECT_EQ(cmd(kDisarm), 0);
  EXPECT_EQ(dev.state(), kDeviceIdle);
  EXPECT_EQ(cmd(kArm), 0);
  ASSERT_EQ(cmd_msg(coil(7, 1000)), 0);
  EXPECT_EQ(cmd(kClearFaults), 0);
  EXPECT_EQ(hal.coils, 0u);
  EXPECT_EQ(dev.state(), kDeviceIdle);
}

TEST_F(DeviceTest, HeartbeatWatchdogSwitchesOffAndLatches) {
  ASSERT_EQ(cmd(kArm), 0);
  ASSERT_EQ(cmd_msg(coil(4, 1000)), 0);
  run_for(2000000, /*heartbeats=*/true);  // heartbeats keep it alive
  EXPECT_EQ(dev.state(), kDeviceArmed);
  EXPECT_EQ(dev.faults(), 0);
  uint32_t silent_from = now;
  streamed.clear();
  run_for(600000, false);
  EXPECT_EQ(dev.state(), kDeviceFault);
  EXPECT_EQ(hal.coils, 0u);
  EXPECT_EQ(dev.faults(), fault_bit(kFaultWatchdog));
  std::vector<Frame> f = fwtest::of_type(streamed, kFault);
  ASSERT_EQ(f.size(), 1u);
  EXPECT_EQ(f[0].coils_when_sent, 0u);  // coils were off before the FAULT frame was queued
  Fault fault;
  ASSERT_TRUE(fault.decode(f[0].payload.data(), static_cast<uint8_t>(f[0].payload.size())));
  EXPECT_EQ(fault.code, kFaultWatchdog);
  // within the watchdog time plus one loop iteration
  int32_t after = static_cast<int32_t>(fault.device_time_us - silent_from);
  EXPECT_GE(after, 400000);  // the last heartbeat was up to 100 ms before silent_from
  EXPECT_LE(after, 500000 + 200);
  EXPECT_EQ(cmd(kArm), kErrFaultActive);
  EXPECT_EQ(cmd(kClearFaults), 0);
  EXPECT_EQ(dev.state(), kDeviceIdle);
  EXPECT_EQ(cmd(kArm), 0);
}

TEST_F(DeviceTest, WatchdogTimeoutIsAParameter) {
  ASSERT_EQ(cmd_msg(param(kParamWatchdogTimeoutS, 0.1f)), 0);
  ASSERT_EQ(cmd(kArm), 0);
  run_for(90000, false);
  EXPECT_EQ(dev.state(), kDeviceArmed);
  run_for(20000, false);
  EXPECT_EQ(dev.state(), kDeviceFault);
}

TEST_F(DeviceTest, ARetransmittedCommandIsNotExecutedAgain) {
  ASSERT_EQ(cmd(kArm), 0);
  uint16_t arm_seq = last_seq;
  ASSERT_EQ(cmd(kDisarm), 0);
  // the host did not see the ARM's ACK and resends it with the same seq: ACKed again, not executed
  std::vector<Frame> f = send(kArm, {}, arm_seq);
  int n = 0;
  EXPECT_EQ(fwtest::reply_of(f, arm_seq, kArm, &n), 0);
  EXPECT_EQ(n, 1);
  EXPECT_EQ(dev.state(), kDeviceIdle);
  // a NACK is remembered as a NACK
  std::vector<Frame> g = send(kSetCoil, {1}, 777);
  EXPECT_EQ(fwtest::reply_of(g, 777, kSetCoil), kErrBadLength);
  ASSERT_EQ(cmd(kArm), 0);
  SetCoil c = coil(3, 1000);
  uint8_t p[8];
  uint8_t len = c.encode(p, sizeof p);
  std::vector<Frame> h = send(kSetCoil, std::vector<uint8_t>(p, p + len), 888);
  EXPECT_EQ(fwtest::reply_of(h, 888, kSetCoil), 0);
  size_t writes = hal.coil_history.size();
  h = send(kSetCoil, std::vector<uint8_t>(p, p + len), 888);
  EXPECT_EQ(fwtest::reply_of(h, 888, kSetCoil), 0);
  EXPECT_EQ(hal.coil_history.size(), writes);
}

TEST_F(DeviceTest, HelloStartsASessionThatCountsItsSeqAfresh) {
  // two hosts one after the other on a powered device, each counting its seq from 0 (SPEC 4, 6)
  Hello h;
  h.host_protocol = 1;
  for (int session = 0; session < 3; ++session) {
    std::vector<Frame> f = send(kHello, {h.host_protocol}, 100);
    EXPECT_EQ(fwtest::reply_of(f, 100, kHello), 0);
    EXPECT_EQ(fwtest::of_type(f, kHelloReply).size(), 1u) << "session " << session;
    f = send(kArm, {}, 101);
    EXPECT_EQ(fwtest::reply_of(f, 101, kArm), 0);
    EXPECT_EQ(dev.state(), kDeviceArmed) << "session " << session << ": ARM executed";
    // within the session a retransmission is still executed once
    ASSERT_EQ(fwtest::reply_of(send(kDisarm, {}, 102), 102, kDisarm), 0);
    f = send(kArm, {}, 101);
    int n = 0;
    EXPECT_EQ(fwtest::reply_of(f, 101, kArm, &n), 0);
    EXPECT_EQ(n, 1);
    EXPECT_EQ(dev.state(), kDeviceIdle) << "session " << session << ": the retransmitted ARM is not executed";
  }
  // a retransmitted HELLO is answered again, with its HELLO_REPLY
  std::vector<Frame> f = send(kHello, {1}, 100);
  f = send(kHello, {1}, 100);
  EXPECT_EQ(fwtest::reply_of(f, 100, kHello), 0);
  EXPECT_EQ(fwtest::of_type(f, kHelloReply).size(), 1u);
}

TEST_F(DeviceTest, UnknownCommandsAreNackedAndOtherDirectionTypesIgnored) {
  std::vector<Frame> f = send(0x20);
  EXPECT_EQ(fwtest::reply_of(f, last_seq, 0x20), kErrUnknownType);
  f = send(kAck, {1, 0, 3});  // a device->host type sent to the device: dropped, not a command
  EXPECT_EQ(fwtest::reply_of(f, last_seq, kAck), -1);
  f = send(kHeartbeat, {1, 2, 3, 4});
  EXPECT_TRUE(fwtest::of_type(f, kAck).empty());  // HEARTBEAT is never acknowledged
}

TEST_F(DeviceTest, RepeatedBadCommandsAreReportedButDoNotLatch) {
  ASSERT_EQ(cmd(kArm), 0);
  std::vector<Frame> all;
  for (int i = 0; i < 10; ++i) {
    std::vector<Frame> f = send(0x30);
    all.insert(all.end(), f.begin(), f.end());
  }
  std::vector<Frame> faults = fwtest::of_type(all, kFault);
  ASSERT_EQ(faults.size(), 1u);
  EXPECT_EQ(faults[0].payload[4], kFaultBadCommand);
  EXPECT_EQ(dev.faults(), 0);
  EXPECT_EQ(dev.state(), kDeviceArmed);
}

TEST_F(DeviceTest, SetParamAnswersWithTheAppliedValue) {
  EXPECT_EQ(cmd_msg(param(kParamMaxCoilsOn, 2.4f)), 0);
  std::vector<Frame> pv = fwtest::of_type(last, kParamValue);
  ASSERT_EQ(pv.size(), 1u);
  ParamValue v;
  ASSERT_TRUE(v.decode(pv[0].payload.data(), static_cast<uint8_t>(pv[0].payload.size())));
  EXPECT_EQ(v.param, kParamMaxCoilsOn);
  EXPECT_FLOAT_EQ(v.value, 2.0f);
  EXPECT_EQ(cmd_msg(param(kParamMaxCoilsOn, 33.0f)), kErrOutOfRange);
  EXPECT_EQ(cmd_msg(param(99, 1.0f)), kErrBadParam);
  EXPECT_TRUE(fwtest::of_type(last, kParamValue).empty());
}

TEST_F(DeviceTest, GetParamAllDeliversEveryParameterThroughASmallTransmitBuffer) {
  hal.capacity = 40;  // room for two PARAM_VALUE frames at a time
  hal.auto_drain = false;
  dev.begin(fwtest::default_config(), now);  // the device learns the transmit buffer's size at begin
  hal.take_frames();
  GetParam g;
  g.param = kParamAll;
  fwtest::feed(dev, fwtest::msg_frame(g, 4242), now);
  std::vector<Frame> got = hal.take_frames();
  for (int i = 0; i < 200; ++i) {
    hal.drain();  // the UART sends
    now += 100;
    dev.poll(now);
    std::vector<Frame> f = hal.take_frames();
    got.insert(got.end(), f.begin(), f.end());
  }
  EXPECT_EQ(fwtest::reply_of(got, 4242, kGetParam), 0);
  std::vector<Frame> pv = fwtest::of_type(got, kParamValue);
  ASSERT_EQ(pv.size(), 21u);
  for (size_t i = 0; i < pv.size(); ++i) EXPECT_EQ(pv[i].payload[0], i + 1);
  GetParam bad;
  bad.param = 0;
  hal.auto_drain = true;
  EXPECT_EQ(cmd_msg(bad), kErrBadParam);
}

TEST_F(DeviceTest, TheTransmitterNeverBlocksAndCountsWhatItDropped) {
  hal.capacity = 20;  // less than most frames: RecordingHal throws if the firmware writes beyond tx_free
  hal.auto_drain = false;
  dev.begin(fwtest::default_config(), now);
  // gate edges (GATE_EVENT is sent at once, not held back for a quiet transmitter) into a buffer that never
  // drains: they must be dropped and counted, never block
  uint32_t level = 0;
  ASSERT_NO_THROW({
    for (int k = 0; k < 100; ++k) {
      level ^= 1u << 8;
      dev.on_gate_sample(level, now);
      run_for(10000, false);
    }
  });
  EXPECT_GT(dev.tx_dropped(), 0);
  // every one of the 100 edges was either sent or counted as dropped
  EXPECT_GE(fwtest::of_type(streamed, kGateEvent).size() + dev.tx_dropped(), 100u);
}

TEST_F(DeviceTest, DeviceHeartbeatAtFiveHertzCarriesStateAndCounters) {
  ASSERT_EQ(cmd(kArm), 0);
  streamed.clear();
  run_for(1000000, true);
  std::vector<Frame> hb = fwtest::of_type(streamed, kHeartbeat);
  EXPECT_GE(hb.size(), 4u);
  EXPECT_LE(hb.size(), 6u);
  DeviceHeartbeat h;
  ASSERT_TRUE(h.decode(hb.back().payload.data(), static_cast<uint8_t>(hb.back().payload.size())));
  EXPECT_EQ(h.state, kDeviceArmed);
  EXPECT_GE(h.rx_frames, 8);  // ARM + the heartbeats before this one
  EXPECT_EQ(h.rx_errors, 0);
}

TEST_F(DeviceTest, GateEdgesAreStreamedWithTheirOwnCounterAndEdgeTime) {
  dev.on_gate_sample(1u << 8, now + 50);
  run_for(1000, false);
  dev.on_gate_sample(0, now + 10);
  uint32_t t_clear = now + 10;
  run_for(1000, false);
  std::vector<Frame> ge = fwtest::of_type(streamed, kGateEvent);
  ASSERT_EQ(ge.size(), 2u);
  GateEvent a, b;
  ASSERT_TRUE(a.decode(ge[0].payload.data(), static_cast<uint8_t>(ge[0].payload.size())));
  ASSERT_TRUE(b.decode(ge[1].payload.data(), static_cast<uint8_t>(ge[1].payload.size())));
  EXPECT_EQ(a.counter, 0);
  EXPECT_EQ(b.counter, 1);
  EXPECT_EQ(a.gate, 8);
  EXPECT_EQ(a.blocked, 1);
  EXPECT_EQ(a.device_time_us, 1050u);
  EXPECT_EQ(b.blocked, 0);
  EXPECT_EQ(b.device_time_us, t_clear);
}

TEST_F(DeviceTest, AGateNoMagnetCanExplainIsMagnetLostWhileArmed) {
  ASSERT_EQ(cmd(kArm), 0);
  dev.on_gate_sample(1u << 14, now);
  run_for(2000, true);
  EXPECT_EQ(dev.state(), kDeviceFault);
  EXPECT_EQ(dev.faults(), fault_bit(kFaultMagnetLost));
  std::vector<Frame> f = fwtest::of_type(streamed, kFault);
  ASSERT_EQ(f.size(), 1u);
  EXPECT_EQ(f[0].payload[4], kFaultMagnetLost);
  EXPECT_EQ(f[0].payload[5], 0);  // magnet 1
  // a scenario needs a valid estimate again
  ASSERT_EQ(cmd(kClearFaults), 0);
  ASSERT_EQ(cmd(kArm), 0);
  EXPECT_EQ(cmd_msg(scenario(1)), kErrBadState);
  SetEstimate se;
  se.angle1_cdeg = 9000;
  se.angle2_cdeg = 27000;
  EXPECT_EQ(cmd_msg(se), 0);
  EXPECT_EQ(cmd_msg(scenario(1)), 0);
}

TEST_F(DeviceTest, RunScenarioIsValidated) {
  EXPECT_EQ(cmd_msg(scenario(1)), kErrBadState);  // not armed
  ASSERT_EQ(cmd(kArm), 0);
  EXPECT_EQ(cmd_msg(scenario(1, 7)), kErrBadLaw);
  EXPECT_EQ(cmd_msg(scenario(1, 3)), kErrBadLaw);
  EXPECT_EQ(cmd_msg(scenario(6)), kErrOutOfRange);
  RunScenario c = scenario(0);
  c.target1_cdeg = 36000;
  EXPECT_EQ(cmd_msg(c), kErrOutOfRange);
  c.target1_cdeg = 9000;
  c.target2_cdeg = 27000;
  c.n1 = 1;
  c.coils[0] = 32;
  EXPECT_EQ(cmd_msg(c), kErrOutOfRange);
  EXPECT_EQ(cmd(kRunScenario, {0, 13, 0, 0, 0, 0, 0, 2, 0, 5}), kErrBadLength);  // n1 = 2, one coil given
  EXPECT_EQ(dev.state(), kDeviceArmed);
  EXPECT_EQ(hal.coils, 0u);
}

TEST_F(DeviceTest, Scenario1StartsWithTheCoilsNextToEachMagnet) {
  ASSERT_EQ(cmd(kArm), 0);
  ASSERT_EQ(cmd_msg(scenario(1, kLawEq13)), 0);
  EXPECT_EQ(last[0].type, kAck);
  std::vector<Frame> st = fwtest::of_type(last, kScenarioStatus);
  ASSERT_EQ(st.size(), 1u);
  ScenarioStatus s;
  ASSERT_TRUE(s.decode(st[0].payload.data(), static_cast<uint8_t>(st[0].payload.size())));
  EXPECT_EQ(s.state, kScenarioRunning);
  EXPECT_EQ(s.scenario, 1);
  EXPECT_EQ(s.law, 13);
  EXPECT_EQ(dev.state(), kDeviceRunning);
  run_for(2000, true);
  // magnet 1 (90 deg, attracted) is pulled by coil index 9 (paper coil 10, Section 3.4); magnet 2 (270 deg,
  // pushed on this unidirectional board) is pushed off towards 202.5 deg by coil 25, behind it. These are
  // the first outputs: the estimator's motion model then has the magnets moving, and the laws follow it.
  uint32_t first = 0;
  for (uint32_t c : hal.coil_history) {
    if (c) {
      first = c;
      break;
    }
  }
  EXPECT_EQ(first, (1u << 9) | (1u << 25));
  EXPECT_TRUE(hal.coils & (1u << 9));
  EXPECT_EQ(dev.plan(0).coils[0], 9);
  EXPECT_EQ(dev.plan(0).coils[dev.plan(0).n_steps - 1], 14);  // paper coil 15
  EXPECT_EQ(dev.plan(1).coils[0], 23);
  EXPECT_EQ(dev.plan(1).coils[dev.plan(1).n_steps - 1], 18);  // paper coil 19
  EXPECT_EQ(cmd_msg(scenario(2)), kErrBadState);  // one at a time
  EXPECT_EQ(cmd_msg(param(kParamIMaxA, 5.0f)), kErrBadState);
  EXPECT_EQ(cmd_msg(coil(3, 100)), kErrBadState);
  EXPECT_EQ(cmd(kStopScenario), 0);
  EXPECT_EQ(hal.coils, 0u);
  EXPECT_EQ(dev.state(), kDeviceArmed);
  EXPECT_EQ(dev.scenario_state(), kScenarioAborted);
  EXPECT_EQ(dev.scenario_result(), kResultAborted);
}

TEST_F(DeviceTest, TheCoilsAtOnceLimitHoldsDuringAScenario) {
  ASSERT_EQ(cmd_msg(param(kParamMaxCoilsOn, 1.0f)), 0);
  ASSERT_EQ(cmd(kArm), 0);
  ASSERT_EQ(cmd_msg(scenario(1, kLawEq13)), 0);
  run_for(5000, true);
  EXPECT_EQ(popcount32(hal.coils), 1);
  EXPECT_LE(hal.max_coils_seen, 1u);
}

TEST_F(DeviceTest, StepMagnetStepsOneMagnetCoilByCoil) {
  ASSERT_EQ(cmd(kArm), 0);
  StepMagnet sm;
  sm.magnet = 2;
  sm.steps = 1;
  EXPECT_EQ(cmd_msg(sm), kErrOutOfRange);
  sm.magnet = 0;
  sm.steps = 2;
  EXPECT_EQ(cmd_msg(sm), 0);
  run_for(2000, true);
  EXPECT_EQ(dev.state(), kDeviceRunning);
  EXPECT_EQ(hal.coils, 1u << 9);  // first stop: coil 9, for STEP_DWELL_S
  run_for(1000000, true);
  EXPECT_EQ(hal.coils, 1u << 10);
}

TEST_F(DeviceTest, TiltInterlockAndTare) {
  EXPECT_EQ(cmd(kTareTilt), kErrNoImu);
  dev.set_imu_present(true);
  dev.on_accel(0, 0, 16384, now);
  run_for(1000, false);
  EXPECT_EQ(cmd(kTareTilt), 0);
  ASSERT_EQ(cmd(kArm), 0);
  ASSERT_EQ(cmd_msg(coil(0, 1000)), 0);
  // 40 degrees of roll, beyond TILT_LIMIT_DEG = 30
  dev.on_accel(0, 10531, 12551, now);
  run_for(20000, true);
  EXPECT_EQ(dev.state(), kDeviceFault);
  EXPECT_EQ(dev.faults(), fault_bit(kFaultTiltLimit));
  EXPECT_EQ(hal.coils, 0u);
  // TILT_SAMPLE streamed
  EXPECT_FALSE(fwtest::of_type(streamed, kTiltSample).empty());
}

TEST_F(DeviceTest, ImuFailureIsReportedAndRemovesTheCapability) {
  dev.set_imu_present(true);
  EXPECT_NE(dev.capabilities() & kCapImu, 0);
  ASSERT_EQ(cmd(kArm), 0);
  dev.on_imu_failed(now);
  std::vector<Frame> f = hal.take_frames();
  ASSERT_EQ(fwtest::of_type(f, kFault).size(), 1u);
  EXPECT_EQ(dev.capabilities() & kCapImu, 0);
  EXPECT_EQ(dev.state(), kDeviceArmed);  // IMU faults do not latch
  EXPECT_EQ(cmd(kTareTilt), kErrNoImu);
}

TEST_F(DeviceTest, SetEstimateIsCheckedAndRefusedWhileRunning) {
  SetEstimate se;
  se.angle1_cdeg = 36000;
  se.angle2_cdeg = 0;
  EXPECT_EQ(cmd_msg(se), kErrOutOfRange);
  se.angle1_cdeg = 4500;
  se.angle2_cdeg = 20000;
  EXPECT_EQ(cmd_msg(se), 0);
  EXPECT_EQ(dev.estimator().magnet(0).angle_e4, 450000);
  ASSERT_EQ(cmd(kArm), 0);
  ASSERT_EQ(cmd_msg(scenario(5)), 0);
  EXPECT_EQ(cmd_msg(se), kErrBadState);
}

TEST_F(DeviceTest, StepMagnetOntoOrPastTheOtherMagnetIsRefused) {
  ASSERT_EQ(cmd(kArm), 0);
  StepMagnet sm;
  sm.magnet = 0;
  sm.steps = 16;  // 90 + 16 * 11.25 = 270: onto magnet 2
  EXPECT_EQ(cmd_msg(sm), kErrOutOfRange);
  sm.steps = -17;  // down through 0 degrees and on round to 270: onto magnet 2 the other way
  EXPECT_EQ(cmd_msg(sm), kErrOutOfRange);
  sm.magnet = 1;
  sm.steps = -16;
  EXPECT_EQ(cmd_msg(sm), kErrOutOfRange);
  sm.steps = -15;  // next to magnet 1: allowed
  EXPECT_EQ(cmd_msg(sm), 0);
}

TEST_F(DeviceTest, AFaultSendsTheCoilsOffStateBeforeItsFaultFrame) {
  ASSERT_EQ(cmd(kArm), 0);
  ASSERT_EQ(cmd_msg(coil(8, 4000)), 0);
  streamed.clear();
  run_for(700000, false);  // no heartbeats: FAULT WATCHDOG
  size_t i_fault = streamed.size(), i_off = streamed.size();
  for (size_t i = 0; i < streamed.size(); ++i) {
    if (streamed[i].type == kFault && i_fault == streamed.size()) i_fault = i;
    if (streamed[i].type == kCoilState && i_off == streamed.size()) {
      CoilState c;
      ASSERT_TRUE(c.decode(streamed[i].payload.data(), static_cast<uint8_t>(streamed[i].payload.size())));
      if (c.energised == 0) i_off = i;
    }
  }
  ASSERT_LT(i_fault, streamed.size());
  EXPECT_LT(i_off, i_fault);
}

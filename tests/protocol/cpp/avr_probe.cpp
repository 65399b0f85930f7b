// Runs the same protocol operations on the ATmega2560 (under simavr) and on the host, printing every result;
// avr_probe_check.sh diffs the two outputs, so any host/AVR difference (16-bit int, the avr-libc CRC
// assembly, PROGMEM tables, float layout) shows up. Only <stdint.h>/<string.h>: this file is also AVR code.
#include <stdint.h>
#include <string.h>

#include "emass_frame.h"
#include "emass_messages.h"

using namespace emass;

namespace {

void (*g_sink)(char);
uint8_t g_column = 0;

// simavr's UART console breaks lines of more than ~250 characters: wrap at 100 on both targets.
void g_put(char c) {
  if (c != '\n' && g_column == 100) {
    g_sink('\n');
    g_column = 0;
  }
  g_sink(c);
  g_column = c == '\n' ? 0 : static_cast<uint8_t>(g_column + 1);
}

void put_str(const char* s) {
  while (*s) g_put(*s++);
}
void put_hex8(uint8_t v) {
  const char* d = "0123456789abcdef";
  g_put(d[v >> 4]);
  g_put(d[v & 15]);
}
void put_hex16(uint16_t v) {
  put_hex8(static_cast<uint8_t>(v >> 8));
  put_hex8(static_cast<uint8_t>(v));
}
void put_hex32(uint32_t v) {
  put_hex16(static_cast<uint16_t>(v >> 16));
  put_hex16(static_cast<uint16_t>(v));
}
void put_bytes(const uint8_t* p, size_t n) {
  for (size_t i = 0; i < n; ++i) put_hex8(p[i]);
}
void nl() { g_put('\n'); }

void put_stats(const DecoderStats& s) {
  put_str("stats ");
  const uint16_t v[] = {s.frames, s.bad_cobs, s.too_short, s.bad_crc, s.bad_version, s.unknown_type, s.bad_length,
                        s.oversize};
  for (uint8_t i = 0; i < 8; ++i) {
    put_hex16(v[i]);
    g_put(' ');
  }
  put_hex32(s.bytes_discarded);
  nl();
}

// Deterministic pseudo-random bytes, identical on both targets (32-bit arithmetic only).
uint32_t g_lcg = 12345;
uint8_t rnd() {
  g_lcg = g_lcg * 1103515245UL + 12345UL;
  return static_cast<uint8_t>(g_lcg >> 16);
}

// Encodes `m` as a frame, prints it, decodes it back with a decoder of `dir`, decodes the struct and
// prints its re-encoded payload (which must be the same bytes on both targets).
template <class M>
void round_trip(const char* name, const M& m, uint16_t seq, Direction dir) {
  uint8_t wire[kMaxWire];
  size_t n = encode_message(m, seq, wire, sizeof wire);
  put_str(name);
  g_put(' ');
  put_bytes(wire, n);
  FrameDecoder dec(dir);
  bool got = false;
  for (size_t i = 0; i < n; ++i) got = dec.push(wire[i]);
  if (!got) {
    put_str(" NOT DECODED");
    nl();
    return;
  }
  M back;
  memset(&back, 0, sizeof back);
  bool ok = back.decode(dec.payload(), dec.payload_len());
  uint8_t payload[kMaxPayload];
  uint8_t len = back.encode(payload, sizeof payload);
  put_str(ok ? " decoded " : " STRUCT DECODE FAILED ");
  put_hex16(dec.seq());
  g_put(' ');
  put_bytes(payload, len);
  nl();
}

}  // namespace

// Prints the probe's results through `put`. Returns the number of self-check failures.
int emass_probe(void (*put)(char)) {
  g_sink = put;
  int failures = 0;

  static const uint8_t check[] = {'1', '2', '3', '4', '5', '6', '7', '8', '9'};
  put_str("crc check ");
  put_hex16(crc16(check, sizeof check));
  nl();
  // crc16_update is avr-libc's _crc_xmodem_update on AVR: compare it with the portable one on 65536 pairs.
  uint32_t diffs = 0;
  uint16_t acc = 0;
  for (uint32_t state = 0; state < 0x10000UL; state += 257) {
    for (uint16_t b = 0; b < 256; ++b) {
      uint16_t a = crc16_update(static_cast<uint16_t>(state), static_cast<uint8_t>(b));
      if (a != crc16_update_portable(static_cast<uint16_t>(state), static_cast<uint8_t>(b))) ++diffs;
      acc = static_cast<uint16_t>(acc ^ a);
    }
  }
  put_str("crc pairs differing ");
  put_hex32(diffs);
  put_str(" xor ");
  put_hex16(acc);
  nl();
  failures += diffs != 0;

  Hello hello = {kProtocolVersion};
  round_trip("hello", hello, 0, kToDevice);
  HostHeartbeat hhb = {0xFFFFFFFFUL};
  round_trip("host_heartbeat", hhb, 65535, kToDevice);
  SetParam sp = {kParamDeadBandDeg, 0.1125f};
  round_trip("set_param", sp, 1, kToDevice);
  GetParam gp = {kParamAll};
  round_trip("get_param", gp, 2, kToDevice);
  SetCoil sc = {31, -32768, 65535};
  round_trip("set_coil", sc, 3, kToDevice);
  RunScenario rs;
  memset(&rs, 0, sizeof rs);
  rs.scenario = kScenarioCustom;
  rs.law = kLawEq13;
  rs.target1_cdeg = 35999;
  rs.target2_cdeg = 0;
  rs.n1 = 40;
  rs.n2 = 24;
  for (uint8_t i = 0; i < 64; ++i) rs.coils[i] = static_cast<uint8_t>(i % 32);
  round_trip("run_scenario", rs, 4, kToDevice);
  StepMagnet sm = {1, -128};
  round_trip("step_magnet", sm, 5, kToDevice);
  SetEstimate se = {9000, 27000};
  round_trip("set_estimate", se, 6, kToDevice);
  DeviceHeartbeat dhb = {0x80000000UL, kDeviceFault, 0x01FF, 0, 65535, 0x1234};
  round_trip("device_heartbeat", dhb, 7, kToHost);
  HelloReply hr = {1, 0, 0, 1, 2, {0, 0xFF, 0, 0xAA, 1, 2, 3, 0}, kBoardMega2560, 32, 32,
                   static_cast<uint16_t>(kCapImu | kCapHwWatchdog | kCapSerial1), 0xDEADBEEFUL, kMaxPayload};
  round_trip("hello_reply", hr, 8, kToHost);
  Ack ack = {65535, kRunScenario};
  round_trip("ack", ack, 9, kToHost);
  Nack nack = {0, kSetCoil, kErrOutOfRange};
  round_trip("nack", nack, 10, kToHost);
  ParamValue pv = {kParamIMaxA, -3.4028234663852886e38f};
  round_trip("param_value", pv, 11, kToHost);
  ScenarioStatus ss = {1, kScenarioMotor4, kLawStepping, kScenarioFailed, kResultMagnetLost, 100, 0xFFFFFFFFUL,
                       6750, 11250};
  round_trip("scenario_status", ss, 12, kToHost);
  GateEvent ge = {65535, 0xFFFFFFFFUL, 31, 1};
  round_trip("gate_event", ge, 13, kToHost);
  TiltSample ts = {0, 0, -32768, 32767};
  round_trip("tilt_sample", ts, 14, kToHost);
  CoilState cs;
  memset(&cs, 0, sizeof cs);
  cs.energised = 0xFFFFFFFFUL;
  for (uint8_t i = 0; i < 32; ++i) cs.current_ma[i] = static_cast<int16_t>(i * 1000 - 16000);
  round_trip("coil_state", cs, 15, kToHost);
  MagnetState ms = {7, 8, 35999, -32768, 0, 32767, 0x0F};
  round_trip("magnet_state", ms, 16, kToHost);
  Fault f = {0, kFaultReset, kResetPowerOn | kResetWatchdog};
  round_trip("fault", f, 17, kToHost);
  Text t;
  t.set(kTextWarning, "the quick brown fox jumps over the lazy dog 0123456789 the quick brown fox jumps over the lazy");
  round_trip("text", t, 18, kToHost);

  // COIL_RECORD: the writer's bytes and the reader's transitions (16-bit int and u32 shifts on the AVR)
  {
    int16_t cur[32];
    for (uint8_t i = 0; i < 32; ++i) cur[i] = 10000;
    cur[5] = 2500;
    const uint32_t masks[] = {0x600UL, 0x1800UL, 0x600UL, 0x55555555UL, 0xFF00UL, 0x1FF00UL, 0x20UL, 0, 0x80000001UL};
    uint8_t rec[kMaxPayload];
    CoilRecordWriter w;
    CoilOutputs base = {0x1800UL, 0, 0};
    w.begin(rec, kMaxPayload, 7, 65530, 3, 0xFFFFFF00UL, 10000, base);
    for (uint8_t k = 0; k < 40; ++k) {
      CoilOutputs s = {masks[k % 9], static_cast<uint32_t>(k % 9 == 8 ? 0x80000000UL : 0), cur};
      uint32_t dt = k == 13 ? 0x12345UL : static_cast<uint32_t>(900 + 17 * k);
      if (!w.add(dt, s)) break;
    }
    put_str("coil_record ");
    put_bytes(rec, w.length());
    nl();
    CoilRecordReader r;
    failures += !r.begin(rec, w.length());
    CoilRecordTransition tr;
    put_str("coil_record_read");
    while (r.next(&tr)) {
      g_put(' ');
      put_hex16(tr.index);
      put_hex32(tr.time_us);
      put_hex32(tr.energised);
      put_hex16(static_cast<uint16_t>(tr.current_of(5)));
      put_hex16(static_cast<uint16_t>(tr.current_of(31)));
    }
    nl();
  }

  // A noisy stream: random bytes (many zeros and 0xFF) with valid frames in between, through both directions.
  FrameDecoder to_host(kToHost);
  FrameDecoder to_device(kToDevice);
  uint16_t delivered = 0;
  uint16_t sum = 0;
  for (uint16_t k = 0; k < 400; ++k) {
    uint8_t n = rnd();
    for (uint8_t i = 0; i < n; ++i) {
      uint8_t r = rnd();
      uint8_t b = (r & 7) == 0 ? 0 : (r & 7) == 1 ? 0xFF : rnd();
      if (to_host.push(b)) sum = static_cast<uint16_t>(sum + to_host.type() + to_host.seq());
      if (to_device.push(b)) sum = static_cast<uint16_t>(sum + to_device.type() + to_device.seq());
    }
    uint8_t wire[kMaxWire];
    GateEvent g = {k, static_cast<uint32_t>(k * 1000UL), static_cast<uint8_t>(k % 32), static_cast<uint8_t>(k & 1)};
    size_t w = encode_message(g, k, wire, sizeof wire);
    to_host.push(0);
    for (size_t i = 0; i < w; ++i) {
      if (to_host.push(wire[i])) {
        ++delivered;
        sum = static_cast<uint16_t>(sum + to_host.type() + to_host.seq());
      }
    }
  }
  put_str("noise delivered ");
  put_hex16(delivered);
  put_str(" sum ");
  put_hex16(sum);
  nl();
  put_stats(to_host.stats());
  put_stats(to_device.stats());
  failures += delivered < 400;  // every frame we sent after a delimiter must come out

  put_str(failures == 0 ? "probe PASS" : "probe FAIL");
  nl();
  return failures;
}

#ifdef __AVR__
#include <avr/interrupt.h>
#include <avr/io.h>
#include <avr/sleep.h>

// Cycle costs on the target (Timer1 at F_CPU, no prescaler; simavr is cycle-accurate here). Printed as
// "info" lines, which the host/AVR diff leaves out. Each measured piece is < 65536 cycles.
static uint16_t cycles_now() { return TCNT1; }

static void put_info(const char* name, uint32_t value) {
  put_str("info ");
  put_str(name);
  g_put(' ');
  put_hex32(value);
  nl();
}

static void avr_timing() {
  TCCR1A = 0;
  TCCR1B = 1 << CS10;
  // A realistic device->host stream as the host would see it: alternating GATE_EVENT and TILT_SAMPLE,
  // decoded here with a to_host decoder (the firmware decodes the much sparser command stream).
  uint8_t wire[kMaxWire];
  FrameDecoder dec(kToHost);
  uint32_t decode_cycles = 0, decode_bytes = 0, encode_cycles = 0, frames = 0;
  uint16_t max_push = 0;
  for (uint16_t k = 0; k < 200; ++k) {
    uint16_t t0 = cycles_now();
    size_t n;
    if (k & 1) {
      TiltSample ts = {k, 1000UL * k, static_cast<int16_t>(k - 100), static_cast<int16_t>(-k)};
      n = encode_message(ts, k, wire, sizeof wire);
    } else {
      GateEvent ge = {k, 1000UL * k, static_cast<uint8_t>(k % 32), static_cast<uint8_t>(k & 2 ? 1 : 0)};
      n = encode_message(ge, k, wire, sizeof wire);
    }
    encode_cycles += static_cast<uint16_t>(cycles_now() - t0);
    for (size_t i = 0; i < n; ++i) {
      uint16_t a = cycles_now();
      frames += dec.push(wire[i]);
      uint16_t c = static_cast<uint16_t>(cycles_now() - a);
      decode_cycles += c;
      if (c > max_push) max_push = c;
    }
    decode_bytes += n;
  }
  put_info("stream_frames", frames);
  put_info("stream_bytes", decode_bytes);
  put_info("stream_decode_cycles", decode_cycles);
  put_info("stream_encode_cycles", encode_cycles);
  put_info("stream_max_push_cycles", max_push);
  // Worst case for one push(): the delimiter of a full 96-byte frame (COBS done, CRC over 100 bytes).
  Text t;
  t.set(kTextInfo, "");
  memset(t.text, 'x', kMaxText);
  t.text_len = kMaxText;
  FrameDecoder host(kToHost);
  size_t n = encode_message(t, 1, wire, sizeof wire);
  uint16_t worst = 0;
  uint32_t total = 0;
  for (size_t i = 0; i < n; ++i) {
    uint16_t a = cycles_now();
    host.push(wire[i]);
    uint16_t c = static_cast<uint16_t>(cycles_now() - a);
    total += c;
    if (c > worst) worst = c;
  }
  put_info("max_frame_bytes", n);
  put_info("max_frame_decode_cycles", total);
  put_info("max_frame_worst_push_cycles", worst);
  uint16_t a = cycles_now();
  volatile uint16_t crc = crc16(wire, 100);
  (void)crc;
  put_info("crc_100_bytes_cycles", static_cast<uint16_t>(cycles_now() - a));
  // The firmware's costs of the coil record: one add() (worst over a chattering record) and the framing of
  // a full 96-byte payload.
  {
    int16_t cur[32];
    for (uint8_t i = 0; i < 32; ++i) cur[i] = 10000;
    uint8_t rec[kMaxPayload];
    CoilRecordWriter w;
    CoilOutputs base = {0x600UL, 0, cur};
    w.begin(rec, kMaxPayload, 1, 1, 0, 0, 10000, base);
    uint16_t worst_add = 0;
    const uint32_t masks[] = {0x1800UL, 0x600UL, 0x300600UL, 0xC00600UL, 0x601800UL};
    for (uint8_t k = 0; k < 60; ++k) {
      CoilOutputs st = {masks[k % 5] << (k / 10), 0, cur};
      uint16_t b = cycles_now();
      bool ok = w.add(1000, st);
      uint16_t c = static_cast<uint16_t>(cycles_now() - b);
      if (c > worst_add) worst_add = c;
      if (!ok) break;
    }
    put_info("coil_record_add_worst_cycles", worst_add);
    memset(rec, 0x5A, sizeof rec);
    uint16_t b = cycles_now();
    size_t fw = encode_frame(kCoilRecord, 1, rec, kMaxPayload, wire, sizeof wire);
    put_info("frame_96_encode_cycles", static_cast<uint16_t>(cycles_now() - b));
    put_info("frame_96_wire_bytes", fw);
  }
  put_info("sizeof_frame_decoder", sizeof(FrameDecoder));
}

static void uart_put(char c) {
  while (!(UCSR0A & (1 << UDRE0))) {
  }
  UDR0 = static_cast<uint8_t>(c);
}

// Where the linker put the decoder matters for the 8 KiB budget: keep one in .bss so avr-size shows it.
FrameDecoder g_link_decoder(kToDevice);

int main() {
  UCSR0B = (1 << TXEN0);
  emass_probe(uart_put);
  avr_timing();
  g_link_decoder.push(0);
  cli();
  sleep_cpu();  // simavr exits on sleep with interrupts off
  for (;;) {
  }
}
#else
#include <cstdio>
int main() {
  int failures = emass_probe([](char c) { std::putchar(c); });
  return failures == 0 ? 0 : 1;
}
#endif

#include "test_codecs.h"

#include <cmath>
#include <cstring>
#include <limits>
#include <set>
#include <sstream>
#include <stdexcept>

#include "emass_messages.h"

using namespace emass;

namespace emass_test {

namespace {

// Reads JSON fields into struct members, checking that each value fits its wire type, and remembers which
// keys it used so that a vector field the C++ struct does not have is an error.
struct Filler {
  const json::Value& f;
  std::set<std::string> used;

  const json::Value& get(const char* key) {
    if (!f.has(key)) throw std::runtime_error(std::string("vector has no field '") + key + "'");
    used.insert(key);
    return f[key];
  }
  int64_t integer(const char* key, int64_t lo, int64_t hi) {
    int64_t v = get(key).as_int();
    if (v < lo || v > hi) throw std::runtime_error(std::string("field '") + key + "' out of range: " + std::to_string(v));
    return v;
  }
  void field(const char* k, uint8_t& m) { m = static_cast<uint8_t>(integer(k, 0, 0xFF)); }
  void field(const char* k, int8_t& m) { m = static_cast<int8_t>(integer(k, -128, 127)); }
  void field(const char* k, uint16_t& m) { m = static_cast<uint16_t>(integer(k, 0, 0xFFFF)); }
  void field(const char* k, int16_t& m) { m = static_cast<int16_t>(integer(k, -32768, 32767)); }
  void field(const char* k, uint32_t& m) { m = static_cast<uint32_t>(integer(k, 0, 0xFFFFFFFFLL)); }
  void field(const char* k, float& m) {
    double d = get(k).as_double();
    m = static_cast<float>(d);
    if (!std::isnan(d) && static_cast<double>(m) != d)
      throw std::runtime_error(std::string("field '") + k + "' is not exactly representable in binary32");
  }
  void hex_bytes(const char* k, uint8_t* m, size_t n) {
    Bytes b = from_hex(get(k).str());
    if (b.size() != n) throw std::runtime_error(std::string("field '") + k + "' must have " + std::to_string(n) + " bytes");
    std::memcpy(m, b.data(), n);
  }
  template <class T>
  void list(const char* k, T* m, size_t expected_n) {
    const json::Value& v = get(k);
    if (v.kind != json::Value::kArray || v.size() != expected_n)
      throw std::runtime_error(std::string("field '") + k + "' must be a list of " + std::to_string(expected_n));
    for (size_t i = 0; i < expected_n; ++i) {
      int64_t x = v[i].as_int();
      if (x < std::numeric_limits<T>::min() || x > std::numeric_limits<T>::max())
        throw std::runtime_error(std::string("field '") + k + "' element out of range");
      m[i] = static_cast<T>(x);
    }
  }
  void text(const char* k, char* m, uint8_t& len, size_t cap) {
    const std::string& s = get(k).str();
    if (s.size() > cap) throw std::runtime_error(std::string("field '") + k + "' too long");
    std::memcpy(m, s.data(), s.size());
    len = static_cast<uint8_t>(s.size());
  }
};

// Compares struct members with the JSON fields and collects differences.
struct Checker {
  const json::Value& f;
  std::set<std::string> used;
  std::ostringstream diff;

  bool present(const char* k) {
    if (!f.has(k)) {
      diff << "vector has no field '" << k << "'; ";
      return false;
    }
    used.insert(k);
    return true;
  }
  template <class T>
  void integer(const char* k, T m) {
    if (!present(k)) return;
    int64_t want = f[k].as_int();
    if (static_cast<int64_t>(m) != want) diff << k << ": C++ " << static_cast<int64_t>(m) << " != vector " << want << "; ";
  }
  void field(const char* k, uint8_t m) { integer(k, m); }
  void field(const char* k, int8_t m) { integer(k, m); }
  void field(const char* k, uint16_t m) { integer(k, m); }
  void field(const char* k, int16_t m) { integer(k, m); }
  void field(const char* k, uint32_t m) { integer(k, m); }
  void field(const char* k, float m) {
    if (!present(k)) return;
    double want = f[k].as_double();
    bool same = std::isnan(want) ? std::isnan(m) : static_cast<double>(m) == want;
    if (!same) diff << k << ": C++ " << m << " != vector " << want << "; ";
  }
  void hex_bytes(const char* k, const uint8_t* m, size_t n) {
    if (!present(k)) return;
    Bytes got(m, m + n);
    if (got != from_hex(f[k].str())) diff << k << ": C++ " << to_hex(got) << " != vector " << f[k].str() << "; ";
  }
  template <class T>
  void list(const char* k, const T* m, size_t n) {
    if (!present(k)) return;
    const json::Value& v = f[k];
    bool same = v.kind == json::Value::kArray && v.size() == n;
    for (size_t i = 0; same && i < n; ++i) same = v[i].as_int() == static_cast<int64_t>(m[i]);
    if (!same) diff << k << ": C++ list of " << n << " differs from the vector's; ";
  }
  void text(const char* k, const char* m, uint8_t len, size_t) {
    if (!present(k)) return;
    if (std::string(m, len) != f[k].str()) diff << k << ": C++ '" << std::string(m, len) << "' != vector; ";
  }
};

// One description of each struct's fields, used both to fill and to check (V is Filler or Checker).

#define FIELDS(M) template <class V, class S> void visit_##M(V& v, S& m)
FIELDS(Hello) { v.field("host_protocol", m.host_protocol); }
FIELDS(HostHeartbeat) { v.field("host_time_ms", m.host_time_ms); }
FIELDS(SetParam) { v.field("param", m.param); v.field("value", m.value); }
FIELDS(GetParam) { v.field("param", m.param); }
FIELDS(SetCoil) { v.field("coil", m.coil); v.field("current_ma", m.current_ma); v.field("max_on_ms", m.max_on_ms); }
FIELDS(RunScenario) {
  v.field("scenario", m.scenario); v.field("law", m.law); v.field("flags", m.flags);
  v.field("target1_cdeg", m.target1_cdeg); v.field("target2_cdeg", m.target2_cdeg);
  v.field("n1", m.n1); v.field("n2", m.n2);
  if (static_cast<int>(m.n1) + m.n2 > kMaxScenarioCoils) throw std::runtime_error("n1 + n2 > 64 in the vector");
  v.list("coils1", m.coils, m.n1);
  v.list("coils2", m.coils + m.n1, m.n2);
}
FIELDS(StepMagnet) { v.field("magnet", m.magnet); v.field("steps", m.steps); }
FIELDS(SetEstimate) { v.field("angle1_cdeg", m.angle1_cdeg); v.field("angle2_cdeg", m.angle2_cdeg); }
FIELDS(DeviceHeartbeat) {
  v.field("device_time_us", m.device_time_us); v.field("state", m.state); v.field("faults", m.faults);
  v.field("rx_frames", m.rx_frames); v.field("rx_errors", m.rx_errors); v.field("tx_dropped", m.tx_dropped);
}
FIELDS(HelloReply) {
  v.field("protocol", m.protocol); v.field("protocol_minor", m.protocol_minor); v.field("fw_major", m.fw_major);
  v.field("fw_minor", m.fw_minor); v.field("fw_patch", m.fw_patch); v.hex_bytes("build_hash", m.build_hash, 8);
  v.field("board", m.board); v.field("coil_count", m.coil_count); v.field("gate_count", m.gate_count);
  v.field("capabilities", m.capabilities); v.field("device_time_us", m.device_time_us);
  v.field("max_payload", m.max_payload);
}
FIELDS(Ack) { v.field("acked_seq", m.acked_seq); v.field("acked_type", m.acked_type); }
FIELDS(Nack) { v.field("acked_seq", m.acked_seq); v.field("acked_type", m.acked_type); v.field("error", m.error); }
FIELDS(ParamValue) { v.field("param", m.param); v.field("value", m.value); }
FIELDS(ScenarioStatus) {
  v.field("device_time_us", m.device_time_us); v.field("scenario", m.scenario); v.field("law", m.law);
  v.field("state", m.state); v.field("result", m.result); v.field("progress_pct", m.progress_pct);
  v.field("elapsed_us", m.elapsed_us); v.field("angle1_cdeg", m.angle1_cdeg); v.field("angle2_cdeg", m.angle2_cdeg);
}
FIELDS(GateEvent) {
  v.field("counter", m.counter); v.field("device_time_us", m.device_time_us); v.field("gate", m.gate);
  v.field("blocked", m.blocked);
}
FIELDS(TiltSample) {
  v.field("counter", m.counter); v.field("device_time_us", m.device_time_us); v.field("roll_cdeg", m.roll_cdeg);
  v.field("pitch_cdeg", m.pitch_cdeg);
}
FIELDS(CoilState) {
  v.field("counter", m.counter); v.field("device_time_us", m.device_time_us); v.field("energised", m.energised);
  v.list("current_ma", m.current_ma, m.count());
}
FIELDS(MagnetState) {
  v.field("counter", m.counter); v.field("device_time_us", m.device_time_us);
  v.field("angle1_cdeg", m.angle1_cdeg); v.field("velocity1_ddeg_s", m.velocity1_ddeg_s);
  v.field("angle2_cdeg", m.angle2_cdeg); v.field("velocity2_ddeg_s", m.velocity2_ddeg_s); v.field("flags", m.flags);
}
FIELDS(Fault) { v.field("device_time_us", m.device_time_us); v.field("code", m.code); v.field("detail", m.detail); }
FIELDS(Text) { v.field("level", m.level); v.text("text", m.text, m.text_len, kMaxText); }
#undef FIELDS

void check_all_used(const json::Value& fields, const std::set<std::string>& used, std::ostream* diff) {
  for (const auto& kv : fields.members) {
    if (!used.count(kv.first)) {
      std::string msg = "vector field '" + kv.first + "' has no C++ struct member";
      if (diff) {
        *diff << msg << "; ";
      } else {
        throw std::runtime_error(msg);
      }
    }
  }
}

template <class M, void (*Visit)(Filler&, M&)>
Bytes encode_with(const json::Value& fields) {
  M m;
  std::memset(&m, 0xA5, sizeof m);  // poison: a member the visitor forgets shows up as a wrong byte
  Filler fill{fields, {}};
  Visit(fill, m);
  check_all_used(fields, fill.used, nullptr);
  uint8_t out[kMaxPayload + 8];
  std::memset(out, 0xEE, sizeof out);
  uint8_t n = m.encode(out, kMaxPayload);
  if (n == 0) throw std::runtime_error("C++ encode() returned 0");
  // encode() must not write past its length.
  for (size_t i = n; i < sizeof out; ++i)
    if (out[i] != 0xEE) throw std::runtime_error("C++ encode() wrote past its returned length");
  // nor accept a buffer one byte too small
  uint8_t small[kMaxPayload];
  if (m.encode(small, static_cast<uint8_t>(n - 1)) != 0) throw std::runtime_error("encode() accepted cap = len - 1");
  return Bytes(out, out + n);
}

template <class M, void (*Visit)(Checker&, M&)>
std::string check_with(const Bytes& payload, const json::Value& fields) {
  M m;
  std::memset(&m, 0x5A, sizeof m);
  if (!m.decode(payload.data(), static_cast<uint8_t>(payload.size()))) return "C++ decode() returned false";
  Checker chk{fields, {}, {}};
  Visit(chk, m);
  check_all_used(fields, chk.used, &chk.diff);
  return chk.diff.str();
}

Bytes encode_empty(const json::Value& fields) {
  if (fields.size() != 0) throw std::runtime_error("an empty command's vector has fields");
  return Bytes();
}
std::string check_empty(const Bytes&, const json::Value& fields) {
  return fields.size() == 0 ? "" : "an empty command's vector has fields";
}


// COIL_RECORD has no struct: the writer builds it from the fields, the reader gives the transitions back.
int64_t int_in(const json::Value& v, const char* k, int64_t lo, int64_t hi) {
  int64_t x = v[k].as_int();
  if (x < lo || x > hi) throw std::runtime_error(std::string("field '") + k + "' out of range");
  return x;
}

struct RecordState {
  CoilOutputs out{};
  int16_t currents[32] = {};
};

void state_from(const json::Value& v, uint16_t level, RecordState* st) {
  st->out.energised = static_cast<uint32_t>(int_in(v, "energised", 0, 0xFFFFFFFFLL));
  st->out.negative = static_cast<uint32_t>(int_in(v, "negative", 0, 0xFFFFFFFFLL));
  const json::Value& cur = v["currents_ma"];
  for (int i = 0; i < 32; ++i) st->currents[i] = static_cast<int16_t>(level);
  if (cur.kind != json::Value::kNull) {
    size_t j = 0;
    for (int i = 0; i < 32; ++i) {
      if (!(st->out.energised >> i & 1u)) continue;
      if (j >= cur.size()) throw std::runtime_error("currents_ma shorter than the energised coils");
      int64_t c = cur[j++].as_int();
      if (c < 0 || c > 0x7FFF) throw std::runtime_error("currents_ma value out of range");
      st->currents[i] = static_cast<int16_t>(c);
    }
    if (j != cur.size()) throw std::runtime_error("currents_ma longer than the energised coils");
  }
  st->out.current_ma = st->currents;
}

Bytes encode_coil_record(const json::Value& f) {
  for (const auto& kv : f.members) {
    static const std::set<std::string> known = {"counter", "index", "lost", "t0_us", "level_ma", "base", "entries"};
    if (!known.count(kv.first)) throw std::runtime_error("vector field '" + kv.first + "' is not a COIL_RECORD field");
  }
  const uint16_t level = static_cast<uint16_t>(int_in(f, "level_ma", 0, 0xFFFF));
  RecordState base;
  state_from(f["base"], level, &base);
  uint8_t out[kMaxPayload + 8];
  std::memset(out, 0xEE, sizeof out);
  CoilRecordWriter w;
  if (!w.begin(out, kMaxPayload, static_cast<uint16_t>(int_in(f, "counter", 0, 0xFFFF)),
               static_cast<uint16_t>(int_in(f, "index", 0, 0xFFFF)), static_cast<uint16_t>(int_in(f, "lost", 0, 0xFFFF)),
               static_cast<uint32_t>(int_in(f, "t0_us", 0, 0xFFFFFFFFLL)), level, base.out))
    throw std::runtime_error("CoilRecordWriter::begin() returned false");
  const json::Value& entries = f["entries"];
  for (size_t k = 0; k < entries.size(); ++k) {
    RecordState st;
    state_from(entries[k], level, &st);
    if (!w.add(static_cast<uint32_t>(int_in(entries[k], "dt_us", 0, 0xFFFFFFFFLL)), st.out))
      throw std::runtime_error("CoilRecordWriter::add() returned false for entry " + std::to_string(k));
  }
  for (size_t i = w.length(); i < sizeof out; ++i)
    if (out[i] != 0xEE) throw std::runtime_error("CoilRecordWriter wrote past its length");
  return Bytes(out, out + w.length());
}

std::string check_coil_record(const Bytes& payload, const json::Value& f) {
  CoilRecordReader r;
  if (!r.begin(payload.data(), static_cast<uint8_t>(payload.size()))) return "CoilRecordReader::begin() returned false";
  std::ostringstream diff;
  auto expect = [&](const char* k, int64_t got) {
    if (f[k].as_int() != got) diff << k << ": C++ " << got << " != vector " << f[k].as_int() << "; ";
  };
  expect("counter", r.counter);
  expect("index", r.index);
  expect("lost", r.lost);
  expect("t0_us", r.t0_us);
  expect("level_ma", r.level_ma);
  const json::Value& entries = f["entries"];
  if (r.n != entries.size()) diff << "n: C++ " << int(r.n) << " != vector " << entries.size() << "; ";
  uint32_t t = static_cast<uint32_t>(f["t0_us"].as_int());
  CoilRecordTransition tr;
  for (size_t k = 0; k <= entries.size(); ++k) {
    if (!r.next(&tr)) {
      diff << "reader stopped at " << k << "; ";
      break;
    }
    const json::Value& v = k == 0 ? f["base"] : entries[k - 1];
    if (k > 0) t += static_cast<uint32_t>(v["dt_us"].as_int());
    if (tr.time_us != t) diff << "entry " << k << " time " << tr.time_us << " != " << t << "; ";
    if (tr.index != static_cast<uint16_t>(r.index + k)) diff << "entry " << k << " index; ";
    if (tr.energised != static_cast<uint32_t>(v["energised"].as_int())) diff << "entry " << k << " energised; ";
    if (tr.negative != static_cast<uint32_t>(v["negative"].as_int())) diff << "entry " << k << " negative; ";
    const json::Value& cur = v["currents_ma"];
    if ((cur.kind == json::Value::kNull) != (tr.currents == nullptr)) diff << "entry " << k << " currents form; ";
    size_t j = 0;
    for (uint8_t c = 0; c < 32; ++c) {
      if (!(tr.energised >> c & 1u)) continue;
      int64_t want = cur.kind == json::Value::kNull ? r.level_ma : cur[j++].as_int();
      if (tr.negative >> c & 1u) want = -want;
      if (tr.current_of(c) != want) diff << "entry " << k << " coil " << int(c) << " current; ";
    }
  }
  if (r.next(&tr)) diff << "reader has more entries than the vector; ";
  return diff.str();
}

#define CODEC(NAME, DIR, M) \
  { NAME, DIR, M::kType, &encode_with<M, &visit_##M<Filler, M>>, &check_with<M, &visit_##M<Checker, M>> }
#define EMPTY(NAME, TYPE) \
  { NAME, kToDevice, TYPE, &encode_empty, &check_empty }

}  // namespace

const char* direction_name(Direction dir) { return dir == kToHost ? "to_host" : "to_device"; }

const std::vector<Codec>& codecs() {
  static const std::vector<Codec> table = {
      CODEC("HELLO", kToDevice, Hello),
      CODEC("HEARTBEAT", kToDevice, HostHeartbeat),
      EMPTY("ARM", kArm),
      EMPTY("DISARM", kDisarm),
      EMPTY("ESTOP", kEstop),
      CODEC("SET_PARAM", kToDevice, SetParam),
      CODEC("GET_PARAM", kToDevice, GetParam),
      CODEC("SET_COIL", kToDevice, SetCoil),
      CODEC("RUN_SCENARIO", kToDevice, RunScenario),
      EMPTY("STOP_SCENARIO", kStopScenario),
      EMPTY("TARE_TILT", kTareTilt),
      CODEC("STEP_MAGNET", kToDevice, StepMagnet),
      CODEC("SET_ESTIMATE", kToDevice, SetEstimate),
      EMPTY("CLEAR_FAULTS", kClearFaults),
      CODEC("HEARTBEAT", kToHost, DeviceHeartbeat),
      CODEC("HELLO_REPLY", kToHost, HelloReply),
      CODEC("ACK", kToHost, Ack),
      CODEC("NACK", kToHost, Nack),
      CODEC("PARAM_VALUE", kToHost, ParamValue),
      CODEC("SCENARIO_STATUS", kToHost, ScenarioStatus),
      CODEC("GATE_EVENT", kToHost, GateEvent),
      CODEC("TILT_SAMPLE", kToHost, TiltSample),
      CODEC("COIL_STATE", kToHost, CoilState),
      CODEC("MAGNET_STATE", kToHost, MagnetState),
      CODEC("FAULT", kToHost, Fault),
      CODEC("TEXT", kToHost, Text),
      {"COIL_RECORD", kToHost, kCoilRecord, &encode_coil_record, &check_coil_record},
  };
  return table;
}

const Codec* find_codec(const std::string& name, Direction dir) {
  for (const Codec& c : codecs())
    if (name == c.name && c.direction == dir) return &c;
  return nullptr;
}

}  // namespace emass_test

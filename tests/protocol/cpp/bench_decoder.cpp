// Host throughput of the C++ encoder and decoder on a realistic device->host stream (alternating GATE_EVENT
// and TILT_SAMPLE, as in the Python protocol benchmark). Prints the figures and writes them as JSON:
//   build/host/tests/protocol/cpp/emass_protocol_bench [--out build/bench/protocol_cpp.json]
// Not a test: nothing asserts on speed.
#include <chrono>
#include <cstdio>
#include <cstring>
#include <string>
#include <vector>

#include "emass_frame.h"
#include "emass_messages.h"

using namespace emass;
using Clock = std::chrono::steady_clock;

namespace {

std::vector<uint8_t> realistic_stream(uint32_t frames) {
  std::vector<uint8_t> wire;
  uint8_t buf[kMaxWire];
  for (uint32_t k = 0; k < frames; ++k) {
    size_t n;
    if (k & 1) {
      TiltSample t = {static_cast<uint16_t>(k), k * 10000u, static_cast<int16_t>(k % 500 - 250),
                      static_cast<int16_t>(k % 300 - 150)};
      n = encode_message(t, static_cast<uint16_t>(k), buf, sizeof buf);
    } else {
      GateEvent g = {static_cast<uint16_t>(k), k * 10000u, static_cast<uint8_t>(k % 32), static_cast<uint8_t>(k & 2 ? 1 : 0)};
      n = encode_message(g, static_cast<uint16_t>(k), buf, sizeof buf);
    }
    wire.insert(wire.end(), buf, buf + n);
  }
  return wire;
}

double seconds_since(Clock::time_point t0) { return std::chrono::duration<double>(Clock::now() - t0).count(); }

}  // namespace

int main(int argc, char** argv) {
  std::string out;
  for (int i = 1; i < argc; ++i) {
    if (std::strcmp(argv[i], "--out") == 0 && i + 1 < argc) out = argv[++i];
  }
  const uint32_t kFrames = 200000;
  const int kRepeats = 5;
  std::vector<uint8_t> wire = realistic_stream(kFrames);

  // Decode: best of kRepeats passes (the least disturbed by other processes on a shared machine).
  double best_decode = 1e9;
  uint32_t decoded = 0;
  for (int r = 0; r < kRepeats; ++r) {
    FrameDecoder dec(kToHost);
    uint32_t got = 0;
    uint32_t check = 0;
    Clock::time_point t0 = Clock::now();
    for (uint8_t b : wire) {
      if (dec.push(b)) {
        ++got;
        check += dec.payload()[0];  // touch the payload as a consumer would
      }
    }
    double s = seconds_since(t0);
    if (s < best_decode) best_decode = s;
    decoded = got + (check & 0);  // keep `check` live
    if (dec.stats().resyncs() != 0) {
      std::fprintf(stderr, "bench: unexpected drops %u\n", dec.stats().resyncs());
      return 1;
    }
  }
  if (decoded != kFrames) {
    std::fprintf(stderr, "bench: decoded %u of %u frames\n", decoded, kFrames);
    return 1;
  }

  // Encode: struct -> payload -> frame, the device's path.
  double best_encode = 1e9;
  uint8_t buf[kMaxWire];
  volatile size_t sink = 0;
  for (int r = 0; r < kRepeats; ++r) {
    Clock::time_point t0 = Clock::now();
    for (uint32_t k = 0; k < kFrames; ++k) {
      GateEvent g = {static_cast<uint16_t>(k), k, static_cast<uint8_t>(k % 32), 1};
      sink = sink + encode_message(g, static_cast<uint16_t>(k), buf, sizeof buf);
    }
    double s = seconds_since(t0);
    if (s < best_encode) best_encode = s;
  }

  const double decode_fps = kFrames / best_decode;
  const double decode_mbps = wire.size() / best_decode / 1e6;
  const double encode_fps = kFrames / best_encode;
  std::printf("C++ protocol on this host (%u frames, %zu bytes, best of %d):\n", kFrames, wire.size(), kRepeats);
  std::printf("  decode_frames_per_s %.0f\n  decode_mb_per_s %.1f\n  encode_frames_per_s %.0f\n", decode_fps,
              decode_mbps, encode_fps);
  if (!out.empty()) {
    FILE* f = std::fopen(out.c_str(), "w");
    if (!f) {
      std::perror(out.c_str());
      return 1;
    }
    std::fprintf(f,
                 "{\"implementation\": \"cpp\", \"stream\": \"gate_event+tilt_sample\", \"frames\": %u, "
                 "\"bytes\": %zu, \"decode_frames_per_s\": %.0f, \"decode_mb_per_s\": %.2f, "
                 "\"encode_frames_per_s\": %.0f}\n",
                 kFrames, wire.size(), decode_fps, decode_mbps, encode_fps);
    std::fclose(f);
    std::printf("  written to %s\n", out.c_str());
  }
  return 0;
}

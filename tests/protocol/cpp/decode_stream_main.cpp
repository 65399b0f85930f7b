// Command-line front end of the C++ FrameDecoder for differential tests against the Python decoder.
// stdin: records of  direction:u8 (0 to_host, 1 to_device)  length:u32le  bytes[length]
// stdout, per record: one line "F <type> <seq> <payload hex>" per delivered frame (each followed, for a
// CRC-valid rejection, by nothing: rejections are reported as "R <reason> <type> <seq>"), then
// "S frames bad_cobs too_short bad_crc bad_version unknown_type bad_length oversize bytes_discarded".
#include <cstdint>
#include <cstdio>
#include <vector>

#include "emass_frame.h"

using namespace emass;

int main() {
  std::vector<uint8_t> data;
  for (;;) {
    int d = std::getchar();
    if (d == EOF) break;
    uint8_t len_bytes[4];
    if (std::fread(len_bytes, 1, 4, stdin) != 4) {
      std::fprintf(stderr, "emass_decode_stream: truncated record header\n");
      return 2;
    }
    uint32_t len = len_bytes[0] | len_bytes[1] << 8 | len_bytes[2] << 16 | static_cast<uint32_t>(len_bytes[3]) << 24;
    data.resize(len);
    if (len && std::fread(data.data(), 1, len, stdin) != len) {
      std::fprintf(stderr, "emass_decode_stream: truncated record\n");
      return 2;
    }
    FrameDecoder dec(d == 1 ? kToDevice : kToHost);
    for (uint8_t b : data) {
      if (dec.push(b)) {
        std::printf("F %u %u ", dec.type(), dec.seq());
        for (uint8_t i = 0; i < dec.payload_len(); ++i) std::printf("%02x", dec.payload()[i]);
        std::printf("\n");
      } else {
        Rejection r = dec.last_rejection();
        if (r.reason == kRejectUnknownType || r.reason == kRejectBadLength)
          std::printf("R %s %u %u\n", r.reason == kRejectUnknownType ? "unknown_type" : "bad_length", r.type, r.seq);
      }
    }
    const DecoderStats& s = dec.stats();
    std::printf("S %u %u %u %u %u %u %u %u %u\n", s.frames, s.bad_cobs, s.too_short, s.bad_crc, s.bad_version,
                s.unknown_type, s.bad_length, s.oversize, s.bytes_discarded);
  }
  return 0;
}

// Helpers shared by the C++ protocol tests: hex, the vectors directory, reference implementations.
#ifndef EMASS_TEST_SUPPORT_H
#define EMASS_TEST_SUPPORT_H

#include <cstdint>
#include <string>
#include <vector>

#include "emass_frame.h"
#include "json_reader.h"

namespace emass_test {

typedef std::vector<uint8_t> Bytes;

Bytes from_hex(const std::string& hex);  // throws on odd length / bad digits
std::string to_hex(const Bytes& b);

// The directory of the shared vectors: --vectors-dir=PATH on the command line (set by ctest), else the
// compile-time default EMASS_VECTORS_DIR.
const std::string& vectors_dir();
void set_vectors_dir(const std::string& dir);
json::Value load_vectors(const std::string& file);  // vectors_dir() + "/" + file

// Independent reference implementations (straight from the definitions, not from protocol/cpp).
uint16_t ref_crc16_xmodem(const Bytes& data);  // bit by bit, poly 0x1021
Bytes ref_cobs_encode(const Bytes& data);      // without the delimiter
Bytes ref_cobs_decode(const Bytes& block);     // one block without its delimiter; throws if malformed
Bytes ref_frame(uint8_t type, uint16_t seq, const Bytes& payload, uint8_t version = 1);  // wire bytes with 0x00

// A decoded frame as collected from FrameDecoder.
struct Got {
  uint8_t type;
  uint16_t seq;
  Bytes payload;
  bool operator==(const Got& o) const { return type == o.type && seq == o.seq && payload == o.payload; }
};
std::string describe(const Got& g);

// Feeds `wire` in chunks whose sizes come from a seeded generator (chunk 0 = byte by byte), collecting
// every delivered frame.
std::vector<Got> feed(emass::FrameDecoder& dec, const Bytes& wire, uint32_t chunk_seed = 0);

std::string describe(const emass::DecoderStats& s);

}  // namespace emass_test

#endif

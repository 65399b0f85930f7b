#include "test_support.h"

#include <cstdio>
#include <random>
#include <sstream>
#include <stdexcept>

#ifndef EMASS_VECTORS_DIR
#define EMASS_VECTORS_DIR "protocol/vectors"
#endif

namespace emass_test {

namespace {
std::string& dir_storage() {
  static std::string dir = EMASS_VECTORS_DIR;
  return dir;
}
int hex_digit(char c) {
  if (c >= '0' && c <= '9') return c - '0';
  if (c >= 'a' && c <= 'f') return c - 'a' + 10;
  if (c >= 'A' && c <= 'F') return c - 'A' + 10;
  return -1;
}
}  // namespace

Bytes from_hex(const std::string& hex) {
  if (hex.size() % 2 != 0) throw std::runtime_error("odd-length hex string: " + hex);
  Bytes out;
  out.reserve(hex.size() / 2);
  for (size_t i = 0; i < hex.size(); i += 2) {
    int hi = hex_digit(hex[i]), lo = hex_digit(hex[i + 1]);
    if (hi < 0 || lo < 0) throw std::runtime_error("bad hex digit in: " + hex);
    out.push_back(static_cast<uint8_t>(hi << 4 | lo));
  }
  return out;
}

std::string to_hex(const Bytes& b) {
  static const char* digits = "0123456789abcdef";
  std::string s;
  for (uint8_t x : b) {
    s += digits[x >> 4];
    s += digits[x & 15];
  }
  return s;
}

const std::string& vectors_dir() { return dir_storage(); }
void set_vectors_dir(const std::string& dir) { dir_storage() = dir; }
json::Value load_vectors(const std::string& file) { return json::parse_file(vectors_dir() + "/" + file); }

uint16_t ref_crc16_xmodem(const Bytes& data) {
  uint16_t crc = 0;
  for (uint8_t b : data) {
    crc ^= static_cast<uint16_t>(b << 8);
    for (int k = 0; k < 8; ++k) crc = (crc & 0x8000) ? static_cast<uint16_t>((crc << 1) ^ 0x1021) : static_cast<uint16_t>(crc << 1);
  }
  return crc;
}

Bytes ref_cobs_encode(const Bytes& data) {
  // Cheshire & Baker: split at zeros (and after 254 non-zero bytes), prefix each run with its length + 1.
  Bytes out;
  size_t code_at = 0;
  out.push_back(0);
  uint8_t code = 1;
  for (uint8_t b : data) {
    if (b == 0) {
      out[code_at] = code;
      code_at = out.size();
      out.push_back(0);
      code = 1;
    } else {
      out.push_back(b);
      if (++code == 0xFF) {
        out[code_at] = code;
        code_at = out.size();
        out.push_back(0);
        code = 1;
      }
    }
  }
  out[code_at] = code;
  return out;
}

Bytes ref_cobs_decode(const Bytes& block) {
  Bytes out;
  size_t i = 0;
  while (i < block.size()) {
    uint8_t code = block[i++];
    if (code == 0) throw std::runtime_error("COBS: zero inside a block");
    if (i + code - 1 > block.size()) throw std::runtime_error("COBS: code points past the end");
    out.insert(out.end(), block.begin() + static_cast<long>(i), block.begin() + static_cast<long>(i + code - 1));
    i += code - 1;
    if (code != 0xFF && i < block.size()) out.push_back(0);
  }
  return out;
}

Bytes ref_frame(uint8_t type, uint16_t seq, const Bytes& payload, uint8_t version) {
  Bytes f = {version, type, static_cast<uint8_t>(seq), static_cast<uint8_t>(seq >> 8)};
  f.insert(f.end(), payload.begin(), payload.end());
  uint16_t crc = ref_crc16_xmodem(f);
  f.push_back(static_cast<uint8_t>(crc));
  f.push_back(static_cast<uint8_t>(crc >> 8));
  Bytes w = ref_cobs_encode(f);
  w.push_back(0);
  return w;
}

std::string describe(const Got& g) {
  char head[48];
  std::snprintf(head, sizeof head, "{type 0x%02x seq %u payload ", g.type, g.seq);
  return head + to_hex(g.payload) + "}";
}

std::vector<Got> feed(emass::FrameDecoder& dec, const Bytes& wire, uint32_t chunk_seed) {
  std::vector<Got> got;
  std::mt19937 rng(chunk_seed);
  size_t i = 0;
  while (i < wire.size()) {
    // The C++ decoder is byte-wise by design; chunks only model how a caller drains a UART buffer.
    size_t n = chunk_seed == 0 ? 1 : 1 + rng() % 40;
    for (size_t k = 0; k < n && i < wire.size(); ++k, ++i) {
      if (dec.push(wire[i])) {
        got.push_back(Got{dec.type(), dec.seq(), Bytes(dec.payload(), dec.payload() + dec.payload_len())});
      }
    }
  }
  return got;
}

std::string describe(const emass::DecoderStats& s) {
  std::ostringstream o;
  o << "{frames " << s.frames << ", bad_cobs " << s.bad_cobs << ", too_short " << s.too_short << ", bad_crc "
    << s.bad_crc << ", bad_version " << s.bad_version << ", unknown_type " << s.unknown_type << ", bad_length "
    << s.bad_length << ", oversize " << s.oversize << ", bytes_discarded " << s.bytes_discarded << "}";
  return o.str();
}

}  // namespace emass_test

// Maps the SPEC message names of the vectors to the C++ message structs: fill a struct from a vector's
// "fields", compare a decoded struct with them. One table entry per (name, direction).
#ifndef EMASS_TEST_CODECS_H
#define EMASS_TEST_CODECS_H

#include <string>
#include <vector>

#include "emass_frame.h"
#include "json_reader.h"
#include "test_support.h"

namespace emass_test {

struct Codec {
  const char* name;          // SPEC name, e.g. "GATE_EVENT"
  emass::Direction direction;
  uint8_t type;              // the struct's kType (or the MsgType of an empty command)
  // Builds the C++ struct from `fields` and encodes it; throws std::runtime_error naming a missing,
  // unknown or out-of-range field, or an encode() that fails or writes past its length.
  Bytes (*encode)(const json::Value& fields);
  // Decodes `payload` into the C++ struct and returns "" if every field equals `fields`, else a
  // description of the differences (or of a decode() failure).
  std::string (*check_decode)(const Bytes& payload, const json::Value& fields);
};

const std::vector<Codec>& codecs();
const Codec* find_codec(const std::string& name, emass::Direction dir);
const char* direction_name(emass::Direction dir);  // "to_host" / "to_device"

}  // namespace emass_test

#endif

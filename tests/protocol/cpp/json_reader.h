// A small strict JSON reader for the test vectors (host test code only: STL allowed here).
// Numbers keep their source text so that integers up to 2^64 and binary32 values are read exactly.
#ifndef EMASS_TEST_JSON_READER_H
#define EMASS_TEST_JSON_READER_H

#include <cstdint>
#include <map>
#include <memory>
#include <stdexcept>
#include <string>
#include <vector>

namespace json {

struct Value {
  enum Kind { kNull, kBool, kNumber, kString, kArray, kObject };
  Kind kind = kNull;
  bool boolean = false;
  std::string text;  // kNumber: the literal as written; kString: the decoded UTF-8 bytes
  std::vector<Value> items;
  std::vector<std::pair<std::string, Value>> members;  // in file order

  bool is_object() const { return kind == kObject; }
  bool has(const std::string& key) const;
  const Value& operator[](const std::string& key) const;  // throws if missing
  const Value& operator[](size_t i) const;
  size_t size() const { return kind == kArray ? items.size() : members.size(); }
  const std::string& str() const;
  int64_t as_int() const;  // throws unless an integer literal in int64 range
  double as_double() const;
};

Value parse(const std::string& text);    // throws std::runtime_error with the offset on bad input
Value parse_file(const std::string& path);

}  // namespace json

#endif

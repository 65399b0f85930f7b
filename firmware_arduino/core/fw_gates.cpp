#include "fw_gates.h"

namespace emass {
namespace fw {

void GateDebouncer::reset(uint32_t blocked, uint32_t now_us) {
  stable_ = blocked;
  raw_ = blocked;
  pending_ = 0;
  for (uint8_t g = 0; g < kGates; ++g) since_us_[g] = now_us;
}

void GateDebouncer::sample(uint32_t blocked, uint32_t time_us) {
  uint32_t changed = blocked ^ raw_;
  raw_ = blocked;
  if (!changed) return;
  // A gate that went back to its confirmed level was a glitch: no longer pending. One that moved away from
  // it starts a new run now.
  pending_ = raw_ ^ stable_;
  for (uint32_t started = changed & pending_; started;) since_us_[pop_lowest(&started)] = time_us;
}

uint8_t GateDebouncer::poll(uint32_t now_us, uint32_t debounce_us, GateEdge* out, uint8_t cap) {
  uint8_t n = 0;
  while (pending_ && n < cap) {
    // the oldest confirmed change first, so that edges leave in time order
    int8_t best = -1;
    for (uint32_t left = pending_; left;) {
      uint8_t g = pop_lowest(&left);
      if (dt_us(now_us, since_us_[g]) < static_cast<int32_t>(debounce_us)) continue;
      if (best < 0 || dt_us(since_us_[g], since_us_[best]) < 0) best = static_cast<int8_t>(g);
    }
    if (best < 0) break;
    uint32_t b = bit32(static_cast<uint8_t>(best));
    stable_ ^= b;
    pending_ &= ~b;
    out[n].time_us = since_us_[best];
    out[n].gate = static_cast<uint8_t>(best);
    out[n].blocked = (stable_ & b) ? 1 : 0;
    ++n;
  }
  return n;
}

}  // namespace fw
}  // namespace emass

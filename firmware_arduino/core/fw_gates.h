// Debouncing of the 32 optical gates.
//
// The Arduino layer samples all 32 gate inputs at once at a fixed rate (50 kHz, see docs/DESIGN.md) and hands
// every sample whose levels differ from the previous one to sample(). A gate's change is confirmed once its
// raw level has stayed at the new value for GATE_DEBOUNCE_US; the reported edge time is the start of that
// stable run (the first sample of the new level), so the debounce delays the event but not its timestamp.
#ifndef EMASS_FW_GATES_H
#define EMASS_FW_GATES_H

#include <stdint.h>

#include "fw_geometry.h"

namespace emass {
namespace fw {

struct GateEdge {
  uint32_t time_us;  // device time of the first sample at the new level
  uint8_t gate;      // 0-based gate index
  uint8_t blocked;   // 1 blocked, 0 cleared
};

class GateDebouncer {
 public:
  GateDebouncer() { reset(0, 0); }

  // Forget pending changes; `blocked` (bit g = gate g blocked) becomes the confirmed state.
  void reset(uint32_t blocked, uint32_t now_us);

  // One raw sample (bit g = gate g blocked) taken at time_us. Samples must come in time order.
  void sample(uint32_t blocked, uint32_t time_us);

  // Confirms the changes that have been stable for debounce_us by now_us; writes at most `cap` edges in
  // time order into `out` and returns their number (the rest stay pending for the next call).
  uint8_t poll(uint32_t now_us, uint32_t debounce_us, GateEdge* out, uint8_t cap);

  uint32_t stable() const { return stable_; }  // confirmed levels
  uint32_t raw() const { return raw_; }        // latest raw sample
  uint32_t pending() const { return pending_; }

 private:
  uint32_t stable_;
  uint32_t raw_;
  uint32_t pending_;             // gates whose raw level differs from the confirmed one
  uint32_t since_us_[kGates];    // start of the current raw run of a pending gate
};

}  // namespace fw
}  // namespace emass

#endif  // EMASS_FW_GATES_H

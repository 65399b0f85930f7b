#include "fw_coil_guard.h"

namespace emass {
namespace fw {

void CoilGuard::reset(uint32_t now_us) {
  energised_ = 0;
  warm_ = 0;
  last_tick_us_ = now_us;
  todo_ = 0;
  tick_us_ = now_us;
  fill_ = drain_ = 0;
  for (uint8_t i = 0; i < kCoils; ++i) {
    on_since_us_[i] = now_us;
    max_on_us_[i] = 0;
    heat_us_[i] = 0;
  }
}

uint32_t CoilGuard::capacity_us(const Params& p) { return p.duty_capacity_us; }

void CoilGuard::set_energised(uint32_t energised, uint32_t now_us, const uint32_t* max_on_us) {
  uint32_t newly = energised & ~energised_;
  while (newly) {  // per newly energised coil
    uint8_t i = pop_lowest(&newly);
    on_since_us_[i] = now_us;
    max_on_us_[i] = max_on_us ? max_on_us[i] : 0;
  }
  energised_ = energised;
}

bool CoilGuard::duty_available(uint8_t coil, const Params& p) const {
  if (p.duty_limit_q16 >= 65536u) return true;
  return heat_us_[coil % kCoils] < capacity_us(p);
}

uint8_t CoilGuard::tick(uint32_t now_us, const Params& p, uint8_t* coil) {
  begin_tick(now_us, p);
  uint8_t fault = 0;
  while (pending()) {
    uint8_t c = 0;
    uint8_t f = step(p, &c);
    if (f && !fault) {
      fault = f;
      *coil = c;
    }
  }
  return fault;
}

void CoilGuard::begin_tick(uint32_t now_us, const Params& p) {
  int32_t dt = dt_us(now_us, last_tick_us_);
  todo_ = 0;
  if (dt <= 0) return;
  last_tick_us_ = now_us;
  tick_us_ = now_us;
  // dt <= a few ms in practice; clamp so that dt * D (Q16) fits 32 bits
  uint32_t dtu = dt > 60000 ? 60000u : static_cast<uint32_t>(dt);
  drain_ = (dtu * (p.duty_limit_q16 >> 1)) >> 15;
  fill_ = dtu - drain_;
  todo_ = energised_ | warm_;  // only these have anything to account: typically a handful
}

uint8_t CoilGuard::step(const Params& p, uint8_t* coil) {
  bool limited = p.duty_limit_q16 < 65536u;
  uint32_t cap = limited ? capacity_us(p) : 0;
  uint8_t fault = 0;
  for (uint8_t n = 0; n < kCoilsPerStep && todo_; ++n) {
    uint8_t i = pop_lowest(&todo_);
    uint32_t bit = bit32(i);
    if (energised_ & bit) {
      warm_ |= bit;
      heat_us_[i] += fill_;
      uint32_t max_on = max_on_us_[i] ? max_on_us_[i] : p.coil_max_on_us;
      if (!fault && static_cast<uint32_t>(dt_us(tick_us_, on_since_us_[i])) >= max_on) {  // NOLINT
        fault = kFaultCoilOnTime;
        *coil = i;
      } else if (!fault && limited && heat_us_[i] > cap) {
        fault = kFaultOverTemperature;
        *coil = i;
      }
    } else {
      heat_us_[i] = heat_us_[i] > drain_ ? heat_us_[i] - drain_ : 0;
      if (!heat_us_[i]) warm_ &= ~bit;
    }
  }
  return fault;
}

}  // namespace fw
}  // namespace emass

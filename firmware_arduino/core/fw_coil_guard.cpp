#include "fw_coil_guard.h"

namespace emass {
namespace fw {

void CoilGuard::reset(uint32_t now_us) {
  energised_ = 0;
  last_tick_us_ = now_us;
  for (uint8_t i = 0; i < kCoils; ++i) {
    on_since_us_[i] = now_us;
    max_on_us_[i] = 0;
    heat_us_[i] = 0;
  }
}

uint32_t CoilGuard::capacity_us(const Params& p) { return p.duty_capacity_us; }

uint32_t CoilGuard::drained_us(uint32_t dt, const Params& p) {
  if (dt < 65536u) return (dt * (p.duty_limit_q16 >> 1)) >> 15;  // exact to the microsecond
  // long gaps: dt in units of 1024 us times D in 1/1024 (< 2^32 for any u32 gap; rounded down: an
  // off coil keeps a little more heat than it has, never less)
  return (dt >> 10) * (p.duty_limit_q16 >> 6);
}

uint32_t CoilGuard::heat_us(uint8_t coil, const Params& p, uint32_t now_us) const {
  uint8_t i = coil % kCoils;
  uint32_t h = heat_us_[i];
  if (test32(energised_, i) || !h) return h;
  uint32_t d = drained_us(static_cast<uint32_t>(dt_us(now_us, on_since_us_[i])), p);
  return h > d ? h - d : 0;
}

void CoilGuard::set_energised(uint32_t energised, uint32_t now_us, const uint32_t* max_on_us, const Params& p) {
  uint32_t newly = energised & ~energised_;
  uint32_t off = energised_ & ~energised;
  energised_ = energised;  // (heat_us below: the newly energised ones are still off)
  while (newly) {  // per newly energised coil: its bucket drained while it was off
    uint8_t i = pop_lowest(&newly);
    uint32_t h = heat_us_[i];
    if (h) {
      uint32_t d = drained_us(static_cast<uint32_t>(dt_us(now_us, on_since_us_[i])), p);
      heat_us_[i] = h > d ? h - d : 0;
    }
    on_since_us_[i] = now_us;
    max_on_us_[i] = max_on_us ? max_on_us[i] : 0;
  }
  while (off) on_since_us_[pop_lowest(&off)] = now_us;  // from now on it drains
}

bool CoilGuard::duty_available(uint8_t coil, const Params& p, uint32_t now_us) const {
  if (p.duty_limit_q16 >= 65536u) return true;
  return heat_us(coil, p, now_us) < capacity_us(p);
}

uint8_t CoilGuard::tick(uint32_t now_us, const Params& p, uint8_t* coil) {
  int32_t dt = dt_us(now_us, last_tick_us_);
  if (dt <= 0) return 0;
  last_tick_us_ = now_us;
  bool limited = p.duty_limit_q16 < 65536u;
  // dt <= a few ms in practice; clamp so that dt * D (Q16) fits 32 bits
  uint32_t dtu = dt > 60000 ? 60000u : static_cast<uint32_t>(dt);
  uint32_t fill = dtu - ((dtu * (p.duty_limit_q16 >> 1)) >> 15);
  uint32_t cap = limited ? capacity_us(p) : 0;
  uint8_t fault = 0;
  uint32_t todo = energised_;  // only these have anything to account: a handful
  while (todo) {
    uint8_t i = pop_lowest(&todo);
    heat_us_[i] += fill;
    uint32_t max_on = max_on_us_[i] ? max_on_us_[i] : p.coil_max_on_us;
    if (!fault && static_cast<uint32_t>(dt_us(now_us, on_since_us_[i])) >= max_on) {  // NOLINT
      fault = kFaultCoilOnTime;
      *coil = i;
    } else if (!fault && limited && heat_us_[i] > cap) {
      fault = kFaultOverTemperature;
      *coil = i;
    }
  }
  return fault;
}

}  // namespace fw
}  // namespace emass

// The firmware's main-loop pass, shared by every board: the Mega sketch (arduino/emass_fw.ino) and the
// simulated board (sitl/sitl_board.cpp) run this same code, so the simulated driver schedules input and jobs
// exactly as the flashed firmware does.
//
// Passes alternate between an input pass (the links, the gate samples, the IMU) and a job pass (one
// Device::poll() job): a pass never holds both, which were the loop's worst case together (docs/DESIGN.md
// "Main loop"). The heartbeat watchdog is checked on every pass (poll with light = true on input passes).
//
// Board is a class with (all inlined, no virtual calls on the AVR):
//   uint32_t now_us();                            device time
//   int16_t read_byte(uint8_t link);              next received byte, or -1
//   bool gate_pop(uint32_t* blocked, uint32_t* t) oldest sampled gate change, false if none
//   void imu_poll(uint32_t now_us, Device& d);    advances the IMU reader
//   void mark(uint8_t part);                      end of part 1..3 of an input pass (loop-time diagnostics)
#ifndef EMASS_FW_LOOP_H
#define EMASS_FW_LOOP_H

#include <stdint.h>

#include "fw_device.h"
#include "fw_hal.h"

namespace emass {
namespace fw {

template <class Board>
class MainLoop {
 public:
  static const uint8_t kMaxBytesPerPass = 4;  // per link; 115200 baud brings ~3 bytes per 250 us
  static const uint8_t kMaxGateSamplesPerPass = 8;

  MainLoop() : job_pass_(false) {}

  // One pass of the main loop.
  inline void pass(Board& board, Device& device) {
    if (!job_pass_) {
      uint32_t now = board.now_us();
      if (!feed_link(board, device, kLinkUsb, now)) feed_link(board, device, kLinkBluetooth, now);
      board.mark(1);
      uint32_t blocked, t;
      for (uint8_t n = 0; n < kMaxGateSamplesPerPass && board.gate_pop(&blocked, &t); ++n) {
        device.on_gate_sample(blocked, t);
      }
      board.mark(2);
      board.imu_poll(now, device);
      board.mark(3);
    }
    // an input pass only does the cheap checks (the watchdog), not a job
    device.poll(board.now_us(), !job_pass_);
    job_pass_ = !job_pass_;
  }

  bool next_is_job_pass() const { return job_pass_; }

 private:
  // Returns true if a frame was completed in this pass (its command runs in a later job pass).
  static inline bool feed_link(Board& board, Device& device, uint8_t link, uint32_t now) {
    if (!device.rx_ready(link)) return false;  // its last frame has not been executed yet
    for (uint8_t n = 0; n < kMaxBytesPerPass; ++n) {
      int16_t b = board.read_byte(link);
      if (b < 0) break;
      // at most one frame per link and pass
      if (device.on_byte(link, static_cast<uint8_t>(b), now)) return true;
    }
    return false;
  }

  bool job_pass_;
};

}  // namespace fw
}  // namespace emass

#endif  // EMASS_FW_LOOP_H

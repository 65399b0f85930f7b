// E-MASS coil driver for the Arduino Mega 2560: the main sketch.
//
// All logic lives in the portable core (../core, Device); this file wires it to the board: bytes from the two
// serial links, gate samples from the 50 kHz sampling ISR, accelerometer samples from the TWI state machine,
// the time, and the hardware watchdog, which only this loop pets.
#include <avr/wdt.h>

#include "board_mega.h"
#include "fw_device.h"
#include "twi_imu.h"
#include "uart.h"

#ifndef EMASS_BUILD_HASH
#define EMASS_BUILD_HASH "0000000000000000"
#endif

static MegaHal g_hal;
static emass::fw::Device g_device(g_hal);
static TwiImu g_imu;

// Loop timing in Timer 5 ticks (0.5 us), readable by a debugger or the simavr emulator by symbol name.
extern "C" {
volatile uint16_t emass_loop_ticks_max = 0;
volatile uint32_t emass_loop_count = 0;
// The worst pass split into its parts, in the same ticks: feeding the links, gate samples, IMU, Device::poll
// (where a long pass comes from; read by tests/benchmarks/firmware_cycles.py).
volatile uint16_t emass_loop_worst_parts[4] = {0, 0, 0, 0};
// The Device::poll() job of that pass (Device::last_job()).
volatile uint8_t emass_loop_worst_job = 0;
}

static const uint8_t kMaxBytesPerLoop = 4;  // per link; 115200 baud brings ~3 bytes per 250 us
static const uint8_t kMaxGateSamplesPerLoop = 8;

void setup() {
  // The coils were switched off in .init3 (board_mega.cpp) before the C runtime started.
  board_begin();
  emass::fw::DeviceConfig cfg;
  cfg.capabilities = emass::kCapHwWatchdog | emass::kCapSerial1;
  cfg.board = emass::kBoardMega2560;
  emass::fw::parse_build_hash(EMASS_BUILD_HASH, cfg.build_hash);
  cfg.reset_cause = board_reset_cause();
  cfg.gate_levels = board_gate_levels();
  uint32_t now = board_now_us();
  g_device.begin(cfg, now);
  g_imu.begin(now);
}

// Returns true if a frame was completed in this pass (its command runs in a later job pass).
static bool feed_link(uint8_t link, uint32_t now) {
  if (!g_device.rx_ready(link)) return false;  // its last frame has not been executed yet
  for (uint8_t n = 0; n < kMaxBytesPerLoop; ++n) {
    int16_t b = uart::read(link);
    if (b < 0) break;
    // at most one frame per link and pass
    if (g_device.on_byte(link, static_cast<uint8_t>(b), now)) return true;
  }
  return false;
}

// Passes alternate between the input pass (the links, the gate samples, the IMU) and the job pass (one
// Device::poll() job): a pass never holds both, which were the loop's worst case together (issue 6). The
// heartbeat watchdog is checked on every pass (poll with light = true on input passes).
static bool g_job_pass = false;

void loop() {
  uint16_t t0 = board_ticks();
  wdt_reset();
  bool busy = false;
  uint16_t t1 = t0, t2 = t0, t3 = t0;
  if (!g_job_pass) {
    uint32_t now = board_now_us();
    busy = feed_link(emass::fw::kLinkUsb, now);
    if (!busy) busy = feed_link(emass::fw::kLinkBluetooth, now);
    t1 = board_ticks();
    uint32_t blocked, t;
    for (uint8_t n = 0; n < kMaxGateSamplesPerLoop && board_gate_pop(&blocked, &t); ++n) {
      g_device.on_gate_sample(blocked, t);
    }
    t2 = board_ticks();
    g_imu.poll(now, g_device);
    t3 = board_ticks();
  }
  // an input pass only does the cheap checks (the watchdog), not a job
  g_device.poll(board_now_us(), !g_job_pass);
  g_job_pass = !g_job_pass;
  uint16_t t4 = board_ticks();
  uint16_t dt = static_cast<uint16_t>(t4 - t0);
  if (dt > emass_loop_ticks_max) {
    emass_loop_ticks_max = dt;
    emass_loop_worst_parts[0] = static_cast<uint16_t>(t1 - t0);
    emass_loop_worst_parts[1] = static_cast<uint16_t>(t2 - t1);
    emass_loop_worst_parts[2] = static_cast<uint16_t>(t3 - t2);
    emass_loop_worst_parts[3] = static_cast<uint16_t>(t4 - t3);
    emass_loop_worst_job = g_device.last_job();
  }
  ++emass_loop_count;
}

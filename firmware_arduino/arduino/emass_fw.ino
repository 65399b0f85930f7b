// E-MASS coil driver for the Arduino Mega 2560: the main sketch.
//
// All logic lives in the portable core (../core): Device, and MainLoop, the pass that every board runs (the
// simulated driver runs the same one). This file wires them to the board: bytes from the two serial links,
// gate samples from the 50 kHz sampling ISR, accelerometer samples from the TWI state machine, the time, and
// the hardware watchdog, which only this loop pets.
#include <avr/wdt.h>

#include "board_mega.h"
#include "fw_device.h"
#include "fw_loop.h"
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

// The MainLoop's view of this board.
struct MegaLoopBoard {
  uint16_t marks[4];  // Timer 5 ticks at the start of the pass and after its input parts 1..3
  uint32_t now_us() { return board_now_us(); }
  int16_t read_byte(uint8_t link) { return uart::read(link); }
  bool gate_pop(uint32_t* blocked, uint32_t* t) { return board_gate_pop(blocked, t); }
  void imu_poll(uint32_t now, emass::fw::Device& device) { g_imu.poll(now, device); }
  void mark(uint8_t part) { marks[part] = board_ticks(); }
};

static MegaLoopBoard g_board;
static emass::fw::MainLoop<MegaLoopBoard> g_loop;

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

void loop() {
  uint16_t t0 = board_ticks();
  wdt_reset();
  g_board.marks[0] = g_board.marks[1] = g_board.marks[2] = g_board.marks[3] = t0;
  g_loop.pass(g_board, g_device);
  uint16_t t4 = board_ticks();
  uint16_t dt = static_cast<uint16_t>(t4 - t0);
  if (dt > emass_loop_ticks_max) {
    const uint16_t* m = g_board.marks;
    emass_loop_ticks_max = dt;
    emass_loop_worst_parts[0] = static_cast<uint16_t>(m[1] - t0);
    emass_loop_worst_parts[1] = static_cast<uint16_t>(m[2] - m[1]);
    emass_loop_worst_parts[2] = static_cast<uint16_t>(m[3] - m[2]);
    emass_loop_worst_parts[3] = static_cast<uint16_t>(t4 - m[3]);
    emass_loop_worst_job = g_device.last_job();
  }
  ++emass_loop_count;
}

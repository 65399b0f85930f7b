// The Mega 2560 board layer: time base, gate sampling, coil outputs, serial links, hardware watchdog.
#ifndef EMASS_BOARD_MEGA_H
#define EMASS_BOARD_MEGA_H

#include <stdint.h>

#include "fw_hal.h"

// Gate sampling rate and the derived timestamp error (docs/DESIGN.md "Gates").
#define EMASS_GATE_SAMPLE_HZ 50000u

// Reset cause read from MCUSR in .init3 (SPEC FAULT RESET detail bits), before anything else ran.
uint8_t board_reset_cause(void);

// Timer 5 (free-running 2 MHz time base), Timer 2 (50 kHz gate sampling), UARTs, the hardware watchdog.
void board_begin(void);

// Device time: free-running u32 microseconds since reset (SPEC section 5).
uint32_t board_now_us(void);
// Timer 5 ticks (0.5 us), for loop-time measurement.
uint16_t board_ticks(void);

// Current levels of all gates (bit g = gate g blocked).
uint32_t board_gate_levels(void);
// Oldest gate change sampled by the ISR: returns false if none is waiting.
bool board_gate_pop(uint32_t* blocked, uint32_t* time_us);
// Samples the ISR could not queue (its ring was full): the change is taken again at the next sample.
uint16_t board_gate_overflows(void);

class MegaHal : public emass::fw::Hal {
 public:
  void write_coils(uint32_t energised, uint32_t negative);
  uint16_t tx_free(uint8_t link);
  void tx_write(uint8_t link, const uint8_t* data, uint8_t len);
};

#endif  // EMASS_BOARD_MEGA_H

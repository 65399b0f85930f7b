// Pin map of the E-MASS coil driver on the Arduino Mega 2560 (docs/WIRING.md has the wiring table and the
// reasons). Every coil and every gate is a direct pin:
//   gates 0-7 PORTA, 8-15 PORTC, 16-23 PORTL, 24-31 PORTB: four whole 8-bit ports, so the 50 kHz sampling
//   ISR reads all 32 gates with four port reads;
//   coils 0-7 PORTF (A0-A7), 8-15 PORTK (A8-A15), 16-31 on single pins of PORTE/G/H/J/D.
// Kept free: UART0 PE0/PE1 (USB), UART1 PD2/PD3 (D19/D18, HC-05), TWI PD0/PD1 (D21/D20, MPU-6050).
// No coil is on PB7 (D13): the stk500v2 bootloader drives that LED pin high for about a second after reset.
#ifndef EMASS_PINS_MEGA_H
#define EMASS_PINS_MEGA_H

#include <avr/io.h>
#include <stdint.h>

// Gate levels: a gate module drives its line HIGH while the beam is interrupted (a magnet in the slot).
// Build with -DEMASS_GATE_ACTIVE_LOW=1 for modules that pull low instead.
#ifndef EMASS_GATE_ACTIVE_LOW
#define EMASS_GATE_ACTIVE_LOW 0
#endif

// Single-pin coils 16..31: which port bit of E, G, H, J, D each uses.
#define EMASS_COIL_MASK_E (_BV(PE3) | _BV(PE4) | _BV(PE5))
#define EMASS_COIL_MASK_G (_BV(PG0) | _BV(PG1) | _BV(PG2) | _BV(PG5))
#define EMASS_COIL_MASK_H (_BV(PH0) | _BV(PH1) | _BV(PH3) | _BV(PH4) | _BV(PH5) | _BV(PH6))
#define EMASS_COIL_MASK_J (_BV(PJ0) | _BV(PJ1))
#define EMASS_COIL_MASK_D (_BV(PD7))

// Drives every coil output low and makes it an output. Safe to call from .init3 (no stack frame needed:
// only register writes) and at any time after.
static inline void emass_coil_pins_off(void) {
  PORTF = 0;
  DDRF = 0xFF;
  PORTK = 0;
  DDRK = 0xFF;
  PORTE &= (uint8_t)~EMASS_COIL_MASK_E;
  DDRE |= EMASS_COIL_MASK_E;
  PORTG &= (uint8_t)~EMASS_COIL_MASK_G;
  DDRG |= EMASS_COIL_MASK_G;
  PORTH &= (uint8_t)~EMASS_COIL_MASK_H;
  DDRH |= EMASS_COIL_MASK_H;
  PORTJ &= (uint8_t)~EMASS_COIL_MASK_J;
  DDRJ |= EMASS_COIL_MASK_J;
  PORTD &= (uint8_t)~EMASS_COIL_MASK_D;
  DDRD |= EMASS_COIL_MASK_D;
}

#endif  // EMASS_PINS_MEGA_H

#include "board_mega.h"

#include <Arduino.h>
#include <avr/interrupt.h>
#include <avr/io.h>
#include <avr/wdt.h>

#include "pins_mega.h"
#include "uart.h"

#ifndef EMASS_USB_BAUD
#define EMASS_USB_BAUD 115200
#endif
#ifndef EMASS_BT_BAUD
#define EMASS_BT_BAUD 115200
#endif

// ---------------------------------------------------------------- reset: coils off before anything else

// .noinit: the C runtime's .bss clearing (in .init4) must not wipe what .init3 saved.
static uint8_t g_mcusr __attribute__((section(".noinit")));

// Runs in .init3, right after the stack pointer and r1 are set up and before .data/.bss are initialised and
// before any constructor: the coil outputs are driven low here, and the watchdog is turned off so that a
// watchdog reset cannot repeat itself while the runtime starts (it stays enabled at its shortest period
// after a watchdog reset otherwise).
extern "C" void emass_init3(void) __attribute__((naked, used, section(".init3")));
extern "C" void emass_init3(void) {
  g_mcusr = MCUSR;
  MCUSR = 0;
  wdt_disable();
  emass_coil_pins_off();
}

uint8_t board_reset_cause(void) {
  // MCUSR: PORF bit0, EXTRF bit1, BORF bit2, WDRF bit3 = the SPEC's detail bits. The stk500v2 bootloader
  // clears MCUSR before starting the sketch, so with it this reads 0 (unknown); flashed over ISP it is exact.
  return g_mcusr & 0x0F;
}

// ---------------------------------------------------------------- time base and gate sampling

// Time base: Timer 5 runs free at F_CPU / 8 = 2 MHz; each overflow (32.768 ms) adds 32768 us to the high
// part, so device time = high + TCNT5 / 2 wraps cleanly at 2^32 us (SPEC section 5).
static volatile uint32_t g_time_hi_us;

// Gate sampling: Timer 2 in CTC mode interrupts every 40 ticks of 0.5 us (50 kHz). The ISR compares the four
// gate ports with the last recorded levels and, only on a change, queues the four port values with the
// Timer 5 count of that instant. It is written in assembly because it runs 50,000 times a second: the
// common no-change path costs 46 cycles (entry, 4 port compares, exit; docs/DESIGN.md), 14% of the CPU.
struct GateSample {
  uint8_t tick_lo, tick_hi;  // TCNT5 when the ports were read
  uint8_t port[4];           // PINA, PINC, PINL, PINB
  uint8_t pad[2];            // 8 bytes: the ISR indexes the ring with three shifts
};
static const uint8_t kRing = 32;  // a power of two (the ISR masks with kRing - 1)
volatile GateSample g_gate_ring[kRing];
volatile uint8_t g_gate_head, g_gate_tail;
volatile uint8_t g_gate_last[4];
volatile uint8_t g_gate_overflows;
static const uint8_t kSampleTicks = (F_CPU / 8) / EMASS_GATE_SAMPLE_HZ;  // 40 ticks = 20 us
static const uint32_t kSampleHalfPeriodUs = 1000000u / EMASS_GATE_SAMPLE_HZ / 2;  // 10 us

ISR(TIMER5_OVF_vect) { g_time_hi_us += 32768u; }

ISR(TIMER2_COMPA_vect, ISR_NAKED) {
  asm volatile(
      "push r24\n\t"
      "in r24, __SREG__\n\t"
      "push r24\n\t"
      "push r25\n\t"
      "in r24, %[pina]\n\t"
      "lds r25, %[last]+0\n\t"
      "cp r24, r25\n\t"
      "brne 1f\n\t"
      "in r24, %[pinc]\n\t"
      "lds r25, %[last]+1\n\t"
      "cp r24, r25\n\t"
      "brne 1f\n\t"
      "lds r24, %[pinl]\n\t"
      "lds r25, %[last]+2\n\t"
      "cp r24, r25\n\t"
      "brne 1f\n\t"
      "in r24, %[pinb]\n\t"
      "lds r25, %[last]+3\n\t"
      "cp r24, r25\n\t"
      "breq 3f\n\t"
      // a change: queue {TCNT5, PINA, PINC, PINL, PINB} unless the ring is full
      "1:\n\t"
      "push r30\n\t"
      "push r31\n\t"
      "lds r30, %[head]\n\t"
      "mov r24, r30\n\t"
      "inc r24\n\t"
      "andi r24, %[mask]\n\t"
      "lds r25, %[tail]\n\t"
      "cp r24, r25\n\t"
      "breq 2f\n\t"
      "clr r31\n\t"
      "lsl r30\n\t"
      "lsl r30\n\t"
      "lsl r30\n\t"
      "subi r30, lo8(-(%[ring]))\n\t"
      "sbci r31, hi8(-(%[ring]))\n\t"
      "lds r25, %[t5l]\n\t"  // low byte first: latches the high byte
      "st Z+, r25\n\t"
      "lds r25, %[t5h]\n\t"
      "st Z+, r25\n\t"
      "in r25, %[pina]\n\t"
      "st Z+, r25\n\t"
      "sts %[last]+0, r25\n\t"
      "in r25, %[pinc]\n\t"
      "st Z+, r25\n\t"
      "sts %[last]+1, r25\n\t"
      "lds r25, %[pinl]\n\t"
      "st Z+, r25\n\t"
      "sts %[last]+2, r25\n\t"
      "in r25, %[pinb]\n\t"
      "st Z+, r25\n\t"
      "sts %[last]+3, r25\n\t"
      "sts %[head], r24\n\t"
      "rjmp 4f\n\t"
      "2:\n\t"  // ring full: count it; the change is seen again at the next sample
      "lds r24, %[ovf]\n\t"
      "inc r24\n\t"
      "sts %[ovf], r24\n\t"
      "4:\n\t"
      "pop r31\n\t"
      "pop r30\n\t"
      "3:\n\t"
      "pop r25\n\t"
      "pop r24\n\t"
      "out __SREG__, r24\n\t"
      "pop r24\n\t"
      "reti\n\t" ::[pina] "I"(_SFR_IO_ADDR(PINA)),
      [pinc] "I"(_SFR_IO_ADDR(PINC)), [pinb] "I"(_SFR_IO_ADDR(PINB)), [pinl] "n"(_SFR_MEM_ADDR(PINL)),
      [t5l] "n"(_SFR_MEM_ADDR(TCNT5L)), [t5h] "n"(_SFR_MEM_ADDR(TCNT5H)), [last] "i"(g_gate_last),
      [head] "i"(&g_gate_head), [tail] "i"(&g_gate_tail), [ring] "i"(g_gate_ring), [ovf] "i"(&g_gate_overflows),
      [mask] "M"(kRing - 1));
}

static inline uint32_t gate_bits(uint8_t a, uint8_t c, uint8_t l, uint8_t b) {
  uint32_t v = static_cast<uint32_t>(a) | (static_cast<uint32_t>(c) << 8) | (static_cast<uint32_t>(l) << 16) |
               (static_cast<uint32_t>(b) << 24);
#if EMASS_GATE_ACTIVE_LOW
  v = ~v;
#endif
  return v;
}

uint32_t board_gate_levels(void) { return gate_bits(PINA, PINC, PINL, PINB); }

uint16_t board_gate_overflows(void) { return g_gate_overflows; }

// Reads the time high part and the counter consistently.
static inline void read_time(uint32_t* hi, uint16_t* t) {
  uint8_t s = SREG;
  cli();
  uint16_t c = TCNT5;
  uint32_t h = g_time_hi_us;
  if ((TIFR5 & _BV(TOV5)) && c < 0x8000) h += 32768u;  // overflow pending, not yet counted
  SREG = s;
  *hi = h;
  *t = c;
}

uint32_t board_now_us(void) {
  uint32_t hi;
  uint16_t t;
  read_time(&hi, &t);
  return hi + (t >> 1);
}

uint16_t board_ticks(void) { return TCNT5; }

bool board_gate_pop(uint32_t* blocked, uint32_t* time_us) {
  uint8_t i = g_gate_tail;
  if (i == g_gate_head) return false;
  // the time now, read after the sample was queued: a sample is never younger than it (a time read before
  // the ISR queued it would make the age wrap to 32.8 ms)
  uint32_t now_us = board_now_us();
  const volatile GateSample& s = g_gate_ring[i];
  uint16_t tick = static_cast<uint16_t>(s.tick_lo | (s.tick_hi << 8));
  uint32_t v = gate_bits(s.port[0], s.port[1], s.port[2], s.port[3]);
  g_gate_tail = (i + 1) & (kRing - 1);
  // The sample's age in ticks is valid while it is younger than one timer period (32.8 ms): the main loop
  // drains the ring every iteration, far more often. now_us * 2 mod 2^16 is TCNT5 now (the high part is a
  // multiple of 32768 us). The edge happened within the 20 us before the sample: its best estimate is the
  // middle of that interval, which bounds the timestamp error by half a sampling period.
  uint16_t now_ticks = static_cast<uint16_t>(now_us * 2u);
  uint16_t age = static_cast<uint16_t>(now_ticks - tick);
  *time_us = now_us - (age >> 1) - kSampleHalfPeriodUs;
  *blocked = v;
  return true;
}

void board_begin(void) {
  // The Arduino core's init() set the timers up for PWM and Timer 0 for millis(): the firmware uses neither
  // (no delay(), no millis()), so Timer 0's interrupt is stopped to save its cycles and jitter.
  TIMSK0 = 0;
  ADCSRA = 0;  // the ADC is unused; PORTF and PORTK are coil outputs
  // Gates: inputs without pull-ups (the gate modules drive the lines; docs/WIRING.md).
  DDRA = 0;
  PORTA = 0;
  DDRC = 0;
  PORTC = 0;
  DDRL = 0;
  PORTL = 0;
  DDRB = 0;
  PORTB = 0;
  uint8_t s = SREG;
  cli();
  // Timer 5: normal mode, clk / 8, overflow interrupt
  TCCR5A = 0;
  TCCR5B = 0;
  TCNT5 = 0;
  g_time_hi_us = 0;
  TIFR5 = _BV(TOV5);
  TIMSK5 = _BV(TOIE5);
  TCCR5B = _BV(CS51);
  // Timer 2: CTC, clk / 8, compare A every 40 ticks
  TCCR2A = _BV(WGM21);
  TCCR2B = 0;
  TCNT2 = 0;
  OCR2A = kSampleTicks - 1;
  g_gate_last[0] = PINA;
  g_gate_last[1] = PINC;
  g_gate_last[2] = PINL;
  g_gate_last[3] = PINB;
  g_gate_head = g_gate_tail = 0;
  TIFR2 = _BV(OCF2A);
  TIMSK2 = _BV(OCIE2A);
  TCCR2B = _BV(CS21);
  SREG = s;
  uart::begin(0, EMASS_USB_BAUD);
  uart::begin(1, EMASS_BT_BAUD);
  // Hardware watchdog: petted only by the main loop (emass_fw.ino); a loop stuck for 120 ms resets the MCU,
  // and .init3 switches the coils off again before anything else.
  wdt_enable(WDTO_120MS);
}

// ---------------------------------------------------------------- coils

void MegaHal::write_coils(uint32_t energised, uint32_t negative) {
  (void)negative;  // unidirectional drivers: a reversed current cannot be produced (no BIDIRECTIONAL bit)
  uint8_t b2 = static_cast<uint8_t>(energised >> 16);
  uint8_t b3 = static_cast<uint8_t>(energised >> 24);
  // coils 16..31: 16 PE4, 17 PE5, 18 PG5, 19 PE3, 20 PH3, 21 PH4, 22 PH5, 23 PH6,
  //               24 PJ1, 25 PJ0, 26 PH1, 27 PH0, 28 PD7, 29 PG2, 30 PG1, 31 PG0
  uint8_t e = 0, g = 0, h = 0, j = 0, d = 0;
  if (b2 & 0x01) e |= _BV(PE4);
  if (b2 & 0x02) e |= _BV(PE5);
  if (b2 & 0x04) g |= _BV(PG5);
  if (b2 & 0x08) e |= _BV(PE3);
  if (b2 & 0x10) h |= _BV(PH3);
  if (b2 & 0x20) h |= _BV(PH4);
  if (b2 & 0x40) h |= _BV(PH5);
  if (b2 & 0x80) h |= _BV(PH6);
  if (b3 & 0x01) j |= _BV(PJ1);
  if (b3 & 0x02) j |= _BV(PJ0);
  if (b3 & 0x04) h |= _BV(PH1);
  if (b3 & 0x08) h |= _BV(PH0);
  if (b3 & 0x10) d |= _BV(PD7);
  if (b3 & 0x20) g |= _BV(PG2);
  if (b3 & 0x40) g |= _BV(PG1);
  if (b3 & 0x80) g |= _BV(PG0);
  uint8_t s = SREG;
  cli();  // read-modify-write of ports shared with UART/TWI pins
  PORTF = static_cast<uint8_t>(energised);
  PORTK = static_cast<uint8_t>(energised >> 8);
  PORTE = static_cast<uint8_t>((PORTE & ~EMASS_COIL_MASK_E) | e);
  PORTG = static_cast<uint8_t>((PORTG & ~EMASS_COIL_MASK_G) | g);
  PORTH = static_cast<uint8_t>((PORTH & ~EMASS_COIL_MASK_H) | h);
  PORTJ = static_cast<uint8_t>((PORTJ & ~EMASS_COIL_MASK_J) | j);
  PORTD = static_cast<uint8_t>((PORTD & ~EMASS_COIL_MASK_D) | d);
  SREG = s;
}

// ---------------------------------------------------------------- serial links (never blocking, uart.cpp)

uint16_t MegaHal::tx_free(uint8_t link) { return uart::tx_free(link == emass::fw::kLinkBluetooth ? 1 : 0); }

void MegaHal::tx_write(uint8_t link, const uint8_t* data, uint8_t len) {
  // only called with len <= tx_free(link): never waits
  uart::write(link == emass::fw::kLinkBluetooth ? 1 : 0, data, len);
}

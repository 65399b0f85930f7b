#include "uart.h"

#include <avr/interrupt.h>
#include <avr/io.h>

namespace uart {

namespace {

struct Ring {
  volatile uint8_t rx[kRxSize];
  volatile uint8_t tx[kTxSize];
  volatile uint8_t rx_head, rx_tail;  // kRxSize = 128: 8-bit indices, masked
  volatile uint8_t tx_head, tx_tail;  // kTxSize = 256: 8-bit indices wrap by themselves
  volatile uint16_t overruns;
};

Ring g_ring[kPorts];

inline void rx_byte(Ring& r, uint8_t b) {
  uint8_t next = static_cast<uint8_t>((r.rx_head + 1) & (kRxSize - 1));
  if (next == r.rx_tail) {
    ++r.overruns;
    return;
  }
  r.rx[r.rx_head] = b;
  r.rx_head = next;
}

}  // namespace

// The registers of the two USARTs differ only in their numbers; one switch per call keeps it readable.
void begin(uint8_t port, uint32_t baud) {
  // double speed (U2X): 115200 baud is 16 MHz / (8 * (16 + 1)) = 117647, +2.1%, as the Arduino core does
  uint16_t ubrr = static_cast<uint16_t>((F_CPU / 4 / baud - 1) / 2);
  Ring& r = g_ring[port];
  r.rx_head = r.rx_tail = 0;
  r.tx_head = r.tx_tail = 0;
  r.overruns = 0;
  if (port == 0) {
    UCSR0A = _BV(U2X0);
    UBRR0 = ubrr;
    UCSR0C = _BV(UCSZ01) | _BV(UCSZ00);  // 8N1
    UCSR0B = _BV(RXEN0) | _BV(TXEN0) | _BV(RXCIE0);
  } else {
    UCSR1A = _BV(U2X1);
    UBRR1 = ubrr;
    UCSR1C = _BV(UCSZ11) | _BV(UCSZ10);
    UCSR1B = _BV(RXEN1) | _BV(TXEN1) | _BV(RXCIE1);
  }
}

uint8_t available(uint8_t port) {
  Ring& r = g_ring[port];
  return static_cast<uint8_t>((r.rx_head - r.rx_tail) & (kRxSize - 1));
}

int16_t read(uint8_t port) {
  Ring& r = g_ring[port];
  uint8_t t = r.rx_tail;
  if (t == r.rx_head) return -1;
  uint8_t b = r.rx[t];
  r.rx_tail = static_cast<uint8_t>((t + 1) & (kRxSize - 1));
  return b;
}

uint16_t tx_free(uint8_t port) {
  Ring& r = g_ring[port];
  uint8_t used = static_cast<uint8_t>(r.tx_head - r.tx_tail);
  return static_cast<uint16_t>(kTxSize - 1 - used);
}

void write(uint8_t port, const uint8_t* data, uint8_t len) {
  Ring& r = g_ring[port];
  uint8_t h = r.tx_head;
  for (uint8_t i = 0; i < len; ++i) r.tx[h++] = data[i];
  r.tx_head = h;  // publish the bytes, then make sure the data-register-empty interrupt runs
  if (port == 0) {
    UCSR0B |= _BV(UDRIE0);
  } else {
    UCSR1B |= _BV(UDRIE1);
  }
}

uint16_t rx_overruns(uint8_t port) {
  uint8_t s = SREG;
  cli();
  uint16_t v = g_ring[port].overruns;
  SREG = s;
  return v;
}

}  // namespace uart

ISR(USART0_RX_vect) {
  uint8_t status = UCSR0A;
  uint8_t b = UDR0;
  if (!(status & _BV(FE0))) uart::rx_byte(uart::g_ring[0], b);  // framing errors are dropped here
}

ISR(USART1_RX_vect) {
  uint8_t status = UCSR1A;
  uint8_t b = UDR1;
  if (!(status & _BV(FE1))) uart::rx_byte(uart::g_ring[1], b);
}

ISR(USART0_UDRE_vect) {
  uart::Ring& r = uart::g_ring[0];
  if (r.tx_tail == r.tx_head) {
    UCSR0B &= static_cast<uint8_t>(~_BV(UDRIE0));
    return;
  }
  UDR0 = r.tx[r.tx_tail];
  r.tx_tail = static_cast<uint8_t>(r.tx_tail + 1);
}

ISR(USART1_UDRE_vect) {
  uart::Ring& r = uart::g_ring[1];
  if (r.tx_tail == r.tx_head) {
    UCSR1B &= static_cast<uint8_t>(~_BV(UDRIE1));
    return;
  }
  UDR1 = r.tx[r.tx_tail];
  r.tx_tail = static_cast<uint8_t>(r.tx_tail + 1);
}

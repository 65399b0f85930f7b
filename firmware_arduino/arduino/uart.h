// Interrupt-driven USART0 (USB) and USART1 (HC-05) with byte rings, replacing the Arduino HardwareSerial.
//
// Why not HardwareSerial: its write(buf, n) goes through Print's virtual write(uint8_t) byte by byte, about
// 100 cycles a byte, which made one 20-byte frame cost ~2,000 of the main loop's 4,000-cycle budget; here a
// frame is copied into the ring in one go (~6 cycles a byte) and never blocks (the caller checks tx_free()).
#ifndef EMASS_UART_H
#define EMASS_UART_H

#include <stdint.h>

namespace uart {

const uint8_t kPorts = 2;       // 0: USART0 (USB), 1: USART1 (HC-05)
const uint16_t kRxSize = 128;   // powers of two
const uint16_t kTxSize = 256;

void begin(uint8_t port, uint32_t baud);
uint8_t available(uint8_t port);  // bytes waiting (at most kRxSize - 1)
int16_t read(uint8_t port);       // next byte, -1 if none
uint16_t tx_free(uint8_t port);   // bytes write() can take now
// Copies len <= tx_free(port) bytes into the transmit ring and starts the transmitter.
void write(uint8_t port, const uint8_t* data, uint8_t len);
uint16_t rx_overruns(uint8_t port);  // bytes lost because the receive ring was full

}  // namespace uart

#endif  // EMASS_UART_H

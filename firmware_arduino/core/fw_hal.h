// What the portable core needs from a board: coil outputs and non-blocking byte output per link.
// The Arduino layer (arduino/board_mega.cpp) implements it on the Mega 2560; the host tests implement it
// with recorded frames and coil levels.
#ifndef EMASS_FW_HAL_H
#define EMASS_FW_HAL_H

#include <stdint.h>

namespace emass {
namespace fw {

const uint8_t kLinkUsb = 0;        // Serial (UART0, USB)
const uint8_t kLinkBluetooth = 1;  // Serial1 (UART1, HC-05)
const uint8_t kLinks = 2;

class Hal {
 public:
  // Drives the coil outputs: bit i of `energised` switches coil i on; bit i of `negative` reverses its
  // current (H-bridge boards only; always 0 on unidirectional drivers). Must take effect immediately.
  virtual void write_coils(uint32_t energised, uint32_t negative) = 0;
  // Bytes that tx_write can take on `link` right now without blocking.
  virtual uint16_t tx_free(uint8_t link) = 0;
  // Queues bytes for `link`; called only with len <= tx_free(link).
  virtual void tx_write(uint8_t link, const uint8_t* data, uint8_t len) = 0;

 protected:
  ~Hal() {}  // not deleted through a base pointer: there is no heap
};

}  // namespace fw
}  // namespace emass

#endif  // EMASS_FW_HAL_H

// Non-blocking MPU-6050 reader on the AVR's TWI (I2C) peripheral, interrupt-driven, with timeouts.
//
// The Arduino Wire library waits in loops for the bus (and forever on a stuck bus in this core version), which
// would break the main loop's cycle budget and could hang the firmware with no IMU fitted. Here the TWI
// interrupt advances one small transaction (a register write, or a register-address write and a burst
// read) and poll() only starts transactions, checks for completion and enforces a timeout.
#ifndef EMASS_TWI_IMU_H
#define EMASS_TWI_IMU_H

#include <stdint.h>

#include "fw_device.h"

class TwiImu {
 public:
  static const uint8_t kAddress = 0x68;            // MPU-6050 with AD0 low
  static const uint32_t kSamplePeriodUs = 5000;    // 200 Hz accelerometer reads (TILT at <= 200 Hz)
  static const uint32_t kTimeoutUs = 3000;         // a transaction takes ~250 us at 400 kHz
  static const uint32_t kReprobeUs = 2000000;      // look for an IMU again every 2 s while absent
  static const uint8_t kMaxFailures = 5;           // consecutive failed reads: IMU lost

  TwiImu() : state_(kProbe), failures_(0), started_us_(0), last_us_(0), present_(false) {}

  void begin(uint32_t now_us);
  // Advances the IMU state machine; feeds samples and availability to the device. Never waits.
  void poll(uint32_t now_us, emass::fw::Device& device);
  bool present() const { return present_; }

 private:
  enum State { kProbe, kProbeWait, kWake, kWakeWait, kConfig, kConfigWait, kIdle, kReadWait, kAbsent };
  void fail(uint32_t now_us, emass::fw::Device& device);

  uint8_t state_;
  uint8_t failures_;
  uint32_t started_us_;
  uint32_t last_us_;
  bool present_;
};

#endif  // EMASS_TWI_IMU_H

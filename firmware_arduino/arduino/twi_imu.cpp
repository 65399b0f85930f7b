#include "twi_imu.h"

#include <avr/interrupt.h>
#include <avr/io.h>
#include <util/twi.h>

// ---------------------------------------------------------------- the interrupt-driven transaction

namespace {

enum TxnStatus { kTxnIdle = 0, kTxnBusy, kTxnDone, kTxnError };

volatile uint8_t g_status = kTxnIdle;
volatile uint8_t g_sla;        // 7-bit address << 1
volatile uint8_t g_reg;        // register address written first
volatile uint8_t g_write_len;  // data bytes to write after the register (0 or 1 here)
volatile uint8_t g_write_val;
volatile uint8_t g_read_len;   // bytes to read after a repeated start (0 = write only)
volatile uint8_t g_read_pos;
volatile uint8_t g_reg_sent;
volatile uint8_t g_buf[6];

const uint8_t kTwcrGo = _BV(TWINT) | _BV(TWEN) | _BV(TWIE);

inline void twi_stop() { TWCR = _BV(TWINT) | _BV(TWEN) | _BV(TWSTO); }

void twi_start(uint8_t reg, uint8_t write_len, uint8_t write_val, uint8_t read_len) {
  g_sla = static_cast<uint8_t>(TwiImu::kAddress << 1);
  g_reg = reg;
  g_write_len = write_len;
  g_write_val = write_val;
  g_read_len = read_len;
  g_read_pos = 0;
  g_reg_sent = 0;
  g_status = kTxnBusy;
  TWCR = kTwcrGo | _BV(TWSTA);
}

void twi_reset() {
  // release the bus and the peripheral (a stuck or absent device): TWEN off, then on again
  TWCR = 0;
  TWBR = 12;  // 400 kHz at 16 MHz: F_CPU / (16 + 2 * 12)
  TWSR = 0;
  TWCR = _BV(TWEN);
  g_status = kTxnIdle;
}

}  // namespace

ISR(TWI_vect) {
  switch (TW_STATUS) {
    case TW_START:
      TWDR = g_sla | TW_WRITE;
      TWCR = kTwcrGo;
      break;
    case TW_REP_START:
      TWDR = g_sla | TW_READ;
      TWCR = kTwcrGo;
      break;
    case TW_MT_SLA_ACK:
      TWDR = g_reg;
      g_reg_sent = 1;
      TWCR = kTwcrGo;
      break;
    case TW_MT_DATA_ACK:
      if (g_write_len) {
        g_write_len = 0;
        TWDR = g_write_val;
        TWCR = kTwcrGo;
      } else if (g_read_len) {
        TWCR = kTwcrGo | _BV(TWSTA);  // repeated start for the read
      } else {
        twi_stop();
        g_status = kTxnDone;
      }
      break;
    case TW_MR_SLA_ACK:
      TWCR = g_read_len > 1 ? (kTwcrGo | _BV(TWEA)) : kTwcrGo;
      break;
    case TW_MR_DATA_ACK:
      g_buf[g_read_pos++] = TWDR;
      TWCR = (g_read_len - g_read_pos > 1) ? (kTwcrGo | _BV(TWEA)) : kTwcrGo;
      break;
    case TW_MR_DATA_NACK:
      if (g_read_pos < sizeof g_buf) g_buf[g_read_pos++] = TWDR;
      twi_stop();
      g_status = kTxnDone;
      break;
    default:  // address or data NACKed (no IMU), arbitration lost, bus error
      twi_stop();
      g_status = kTxnError;
      break;
  }
}

// ---------------------------------------------------------------- the state machine

namespace {
const uint8_t kRegWhoAmI = 0x75;
const uint8_t kRegPwrMgmt1 = 0x6B;
const uint8_t kRegConfig = 0x1A;      // DLPF
const uint8_t kRegAccelXoutH = 0x3B;  // 6 bytes: X, Y, Z big-endian
}  // namespace

void TwiImu::begin(uint32_t now_us) {
  PORTD |= _BV(PD0) | _BV(PD1);  // weak pull-ups on SCL/SDA in addition to the module's resistors
  twi_reset();
  state_ = kProbe;
  failures_ = 0;
  last_us_ = now_us;
  present_ = false;
}

void TwiImu::fail(uint32_t now_us, emass::fw::Device& device) {
  twi_reset();
  if (present_) {
    if (++failures_ >= kMaxFailures) {
      present_ = false;
      device.on_imu_failed(now_us);
      state_ = kAbsent;
    } else {
      state_ = kIdle;
    }
  } else {
    state_ = kAbsent;  // no IMU fitted (or it does not answer): capability absent, look again later
    device.set_imu_present(false);
  }
  last_us_ = now_us;
}

void TwiImu::poll(uint32_t now_us, emass::fw::Device& device) {
  uint8_t st = g_status;
  bool waiting = state_ == kProbeWait || state_ == kWakeWait || state_ == kConfigWait || state_ == kReadWait;
  if (waiting) {
    if (st == kTxnError) return fail(now_us, device);
    if (st == kTxnBusy) {
      if (static_cast<int32_t>(now_us - started_us_) > static_cast<int32_t>(kTimeoutUs)) fail(now_us, device);
      return;
    }
  }
  switch (state_) {
    case kAbsent:
      if (static_cast<int32_t>(now_us - last_us_) < static_cast<int32_t>(kReprobeUs)) return;
      state_ = kProbe;
      // fall through
    case kProbe:
      twi_start(kRegWhoAmI, 0, 0, 1);
      started_us_ = now_us;
      state_ = kProbeWait;
      break;
    case kProbeWait: {
      // MPU-6050 answers 0x68; the register-compatible MPU-6500/9250 family 0x70/0x71/0x73
      uint8_t who = g_buf[0];
      if (who == 0x68 || who == 0x70 || who == 0x71 || who == 0x73) {
        state_ = kWake;
      } else {
        fail(now_us, device);
      }
      break;
    }
    case kWake:
      twi_start(kRegPwrMgmt1, 1, 0x01, 0);  // out of sleep, PLL with the X gyro as clock
      started_us_ = now_us;
      state_ = kWakeWait;
      break;
    case kWakeWait:
      state_ = kConfig;
      break;
    case kConfig:
      twi_start(kRegConfig, 1, 0x03, 0);  // DLPF 44 Hz: averages the coils' vibration before the tilt
      started_us_ = now_us;
      state_ = kConfigWait;
      break;
    case kConfigWait:
      present_ = true;
      failures_ = 0;
      device.set_imu_present(true);
      state_ = kIdle;
      break;
    case kIdle:
      if (static_cast<int32_t>(now_us - last_us_) < static_cast<int32_t>(kSamplePeriodUs)) return;
      last_us_ = now_us;
      twi_start(kRegAccelXoutH, 0, 0, 6);
      started_us_ = now_us;
      state_ = kReadWait;
      break;
    case kReadWait: {
      int16_t ax = static_cast<int16_t>((g_buf[0] << 8) | g_buf[1]);
      int16_t ay = static_cast<int16_t>((g_buf[2] << 8) | g_buf[3]);
      int16_t az = static_cast<int16_t>((g_buf[4] << 8) | g_buf[5]);
      failures_ = 0;
      device.on_accel(ax, ay, az, started_us_);
      g_status = kTxnIdle;
      state_ = kIdle;
      break;
    }
  }
}

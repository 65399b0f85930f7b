/* The firmware as a host library: the simulated board of the coil driver (SITL, as ArduPilot runs its
 * autopilot against simulated sensors).
 *
 * The same portable core (../core: Device, MainLoop) and protocol (../../protocol/cpp) that the Mega 2560
 * runs, behind a narrow C ABI for ctypes. The caller owns the time line and the physics: it hands in the
 * bytes the host sent (with their arrival times), the gate edges and accelerometer readings of the
 * mechanism, runs the main loop to a device time, and takes out the bytes the firmware sent and the coil
 * outputs it switched (with their times). Nothing here reads a clock or allocates: the state lives in
 * caller-owned memory of emass_sitl_size() bytes, so a copy of that memory is a snapshot of the device.
 *
 * Board model (sitl_board.cpp): one main-loop pass takes pass_us of device time; gates are sampled on a
 * 50 kHz grid like the Mega's timer ISR (an edge is seen at the next 20 us sample and stamped, as
 * board_mega.cpp does, at the middle of the period before it); the accelerometer is read every 5 ms like
 * the TWI reader (emass_sitl_next_accel_us tells when); each UART transmits at its baud rate (10 bits a
 * byte; 0 = unlimited) from a 256-byte ring like the Mega's.
 */
#ifndef EMASS_SITL_H
#define EMASS_SITL_H

#include <stddef.h>
#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

#define EMASS_SITL_ABI 3

typedef struct {
  uint16_t capabilities; /* Capability bits announced in HELLO_REPLY (IMU follows imu_present) */
  uint8_t board;         /* Board id (2: simulated coil driver) */
  uint8_t reset_cause;   /* FAULT RESET detail after begin */
  uint8_t build_hash[8];
  uint32_t gate_levels;  /* gate levels at start, bit g = gate g blocked */
  uint32_t start_us;     /* device time at begin */
  uint32_t pass_us;      /* device time one main-loop pass takes (>= 1) */
  uint32_t baud[2];      /* transmit rate of link 0 (USB) and 1 (HC-05), 0 = unlimited */
  uint8_t imu_present;
  uint8_t force_ideal;   /* every scenario uses the positions given by emass_sitl_truth */
} emass_sitl_config;

typedef struct {
  uint32_t now_us;
  uint8_t state;            /* DeviceState */
  uint8_t scenario_state;   /* ScenarioState */
  uint8_t scenario_result;  /* ScenarioResult */
  uint8_t scenario_law;     /* the law the last scenario ran */
  uint16_t faults;          /* latched fault bits */
  uint16_t tx_dropped;
  uint32_t energised;       /* coil outputs now */
  uint32_t negative;
  int32_t angle_e4[2];      /* the device's estimates (1e-4 deg) */
  int32_t velocity_mdeg_s[2];
  uint8_t estimate_flags;   /* MAGNET_STATE.flags */
  uint8_t ideal_run;        /* the scenario running now takes emass_sitl_truth positions */
  uint8_t last_fault_code;  /* the last FAULT sent (0 none) and its detail */
  uint8_t last_fault_detail;
  uint32_t passes;
  uint32_t rx_overflows;    /* bytes lost because the receive FIFO was full */
  uint32_t gate_overflows;  /* samples lost because the gate FIFO was full */
} emass_sitl_status;

size_t emass_sitl_size(void);
int emass_sitl_abi(void);
/* Constructs the device in `mem` (emass_sitl_size() bytes, 8-byte aligned) and runs its begin(). */
void emass_sitl_begin(void* mem, const emass_sitl_config* cfg);
/* Bytes arriving on `link`: the first at device time t_us, the next each dt_ns later. Returns how many
 * were taken (the rest did not fit the receive FIFO and are lost, as on a UART). */
uint32_t emass_sitl_rx(void* s, uint8_t link, const uint8_t* data, uint32_t len, uint32_t t_us,
                       uint32_t dt_ns);
/* A gate changed at device time t_us (not before the last edge given). */
void emass_sitl_gate(void* s, uint32_t t_us, uint8_t gate, uint8_t blocked);
/* The accelerometer's raw counts (MPU-6050, +-2 g) from now on. */
void emass_sitl_accel(void* s, int16_t ax, int16_t ay, int16_t az);
/* True magnet positions (1e-4 deg, mdeg/s), used only by scenarios run with ideal sensing. */
void emass_sitl_truth(void* s, const int32_t angle_e4[2], const int32_t velocity_mdeg_s[2]);
/* Runs main-loop passes until device time reaches until_us (or the coil-event record is full, or, with
 * EMASS_SITL_STOP_ON_TX in flags, a pass wrote bytes on link 0); returns the device time reached (the end
 * of the last pass). */
#define EMASS_SITL_STOP_ON_TX 1u
uint32_t emass_sitl_run(void* s, uint32_t until_us, uint32_t flags);
/* Takes the bytes `link` put on its wire since the last call: data into `out`, and per chunk its write
 * time and length. Returns the number of chunks (at most chunk_cap; the rest stay for the next call). */
uint32_t emass_sitl_take_tx(void* s, uint8_t link, uint8_t* out, uint32_t out_cap, uint32_t* chunk_t_us,
                            uint16_t* chunk_len, uint32_t chunk_cap);
/* Chunks `link` has written and the caller has not taken yet. */
uint32_t emass_sitl_tx_chunks(const void* s, uint8_t link);
/* Device time from which the next main-loop pass reads the accelerometer (the caller feeds the reading
 * for that instant). */
uint32_t emass_sitl_next_accel_us(const void* s);
/* Takes the coil output changes since the last call (time, energised, negative). Returns their number. */
uint32_t emass_sitl_take_coils(void* s, uint32_t* t_us, uint32_t* energised, uint32_t* negative,
                               uint32_t cap);
void emass_sitl_get_status(const void* s, emass_sitl_status* out);
/* Parameter value as the device holds it (SET_PARAM units), NaN for an unknown id. */
float emass_sitl_param(const void* s, uint8_t id);

#ifdef __cplusplus
}
#endif

#endif /* EMASS_SITL_H */

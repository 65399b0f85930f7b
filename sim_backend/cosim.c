/* The simulated driver's co-simulation loop: the firmware (firmware_arduino/sitl, its C ABI) and the
 * physics plant (physics/plant.c) on one time line, without Python between the windows (device.py).
 *
 * Each window [t, t + step]: the firmware runs its main loop through the window (the host's bytes are
 * already in its receiver with their arrival times); the plant then advances through the same window
 * with the coil outputs the firmware switched, each change at its instant (piecewise); the gate edges of
 * the window go to the firmware's gate sampler with their times (it takes them in its next passes, as
 * from the Mega's sampling ISR ring: an edge reaches the estimator up to one window late, timestamped
 * exactly); a window ends where the firmware's next accelerometer read is due, and the plant's tilt at
 * that instant becomes the counts that read takes (as the TWI read samples the MPU-6050). While the magnets
 * rest under unchanged coil outputs, windows grow to idle_us (nothing can move until a coil switches).
 *
 * The two libraries are reached through function pointers the caller fills in (cosim.py), so each keeps
 * its own build; all memory is the caller's.
 */
#include <math.h>
#include <stdint.h>
#include <string.h>

#include "physics/plant.h"

typedef struct {
    uint32_t (*run)(void *s, uint32_t until_us, uint32_t flags);
    uint32_t (*take_coils)(void *s, uint32_t *t_us, uint32_t *energised, uint32_t *negative, uint32_t cap);
    void (*gate)(void *s, uint32_t t_us, uint8_t gate, uint8_t blocked);
    void (*accel)(void *s, int16_t ax, int16_t ay, int16_t az);
    void (*truth)(void *s, const int32_t angle_e4[2], const int32_t velocity_mdeg_s[2]);
    uint32_t (*tx_chunks)(const void *s, uint8_t link);
    uint32_t (*next_accel_us)(const void *s);
    int32_t (*plant_advance)(em_plant *P, double dt_s, em_gate_edge *out, int32_t cap);
    void (*plant_set_outputs)(em_plant *P, uint32_t energised, uint32_t negative, double on_a);
    void (*plant_tilt)(em_plant *P, double out_deg[2], int32_t noisy);
    void (*plant_angles)(const em_plant *P, double angle_deg[2], double velocity_deg_s[2]);
} emass_cosim_ops;

static const double RAD_PER_DEG = 0.017453292519943295;

#define COSIM_COILS 64   /* coil events taken per call */
#define COSIM_EDGES 64

typedef struct {
    emass_cosim_ops ops;
    void *fw;
    em_plant *plant;
    /* configuration */
    uint32_t step_us, idle_us;
    int32_t imu, ideal_sensing;
    double coil_on_a, accel_lsb_per_g;
    /* state */
    uint64_t us;          /* device time since boot */
    uint64_t plant_us;    /* the plant's time (it may lag while nothing moves) */
    uint32_t energised, negative;
    int32_t coils_changed;
    uint64_t windows, plant_steps;
} emass_cosim;

int32_t emass_cosim_sizeof(void) { return (int32_t)sizeof(emass_cosim); }
int32_t emass_cosim_ops_sizeof(void) { return (int32_t)sizeof(emass_cosim_ops); }

static uint64_t unwrap(const emass_cosim *c, uint32_t t_us) {
    uint32_t d = t_us - (uint32_t)c->us;
    return (d & 0x80000000u) ? c->us - (uint64_t)(uint32_t)(0u - d) : c->us + d;
}

static int resting_under_same_coils(const emass_cosim *c) {
    return !c->coils_changed && c->plant->st.v[0] == 0.0 && c->plant->st.v[1] == 0.0;
}

/* Bring the plant to t_us (see device.py's _advance_plant). */
static void advance_plant(emass_cosim *c, uint64_t t_us, int force) {
    if (t_us <= c->plant_us) return;
    uint64_t dt_us = t_us - c->plant_us;
    if (!force && dt_us < c->idle_us && resting_under_same_coils(c)) return;
    c->plant_us = t_us;
    c->coils_changed = 0;
    c->plant_steps++;
    em_gate_edge e[COSIM_EDGES];
    double dt = (double)dt_us * 1e-6;
    for (;;) {
        int32_t n = c->ops.plant_advance(c->plant, dt, e, COSIM_EDGES);
        for (int32_t k = 0; k < n; k++)
            c->ops.gate(c->fw, (uint32_t)llrint(e[k].t_s * 1e6), (uint8_t)e[k].gate, (uint8_t)e[k].blocked);
        if (n < COSIM_EDGES) break;
        dt = 0.0;
    }
}

static void feed_truth(emass_cosim *c) {
    double a[2], v[2];
    c->ops.plant_angles(c->plant, a, v);
    int32_t ae[2] = {(int32_t)llrint(a[0] * 1e4), (int32_t)llrint(a[1] * 1e4)};
    int32_t ve[2] = {(int32_t)llrint(v[0] * 1e3), (int32_t)llrint(v[1] * 1e3)};
    c->ops.truth(c->fw, ae, ve);
}

/* The plant's tilt now as MPU-6050 counts: roll about x, pitch about y (as emu://'s co-simulation). */
void emass_cosim_feed_accel(emass_cosim *c) {
    if (!c->imu) return;
    advance_plant(c, c->us, 1);
    double t[2];
    c->ops.plant_tilt(c->plant, t, 1);
    double r = t[0] * RAD_PER_DEG, p = t[1] * RAD_PER_DEG, g = c->accel_lsb_per_g;
    c->ops.accel(c->fw, (int16_t)llrint(-sin(p) * g), (int16_t)llrint(sin(r) * cos(p) * g),
                 (int16_t)llrint(cos(r) * cos(p) * g));
}

/* One window to end_us; 1 if the firmware has bytes to send on link 0. */
static int window(emass_cosim *c, uint64_t end_us, uint32_t flags) {
    c->windows++;
    uint64_t reached = unwrap(c, c->ops.run(c->fw, (uint32_t)end_us, flags));
    uint32_t t[COSIM_COILS], en[COSIM_COILS], ng[COSIM_COILS];
    for (;;) {
        uint32_t n = c->ops.take_coils(c->fw, t, en, ng, COSIM_COILS);
        for (uint32_t k = 0; k < n; k++) {
            advance_plant(c, unwrap(c, t[k]), 1);
            c->energised = en[k], c->negative = ng[k];
            c->coils_changed = 1;
            c->ops.plant_set_outputs(c->plant, en[k], ng[k], c->coil_on_a);
        }
        if (n < COSIM_COILS) break;
    }
    /* the plant follows at least every step (a window cut short by output does not step it) */
    if (reached - c->plant_us >= c->step_us) {
        advance_plant(c, reached, 0);
        if (c->energised || c->ideal_sensing) feed_truth(c);
    }
    c->us = reached;
    if (c->imu && reached >= unwrap(c, c->ops.next_accel_us(c->fw))) emass_cosim_feed_accel(c);
    return c->ops.tx_chunks(c->fw, 0) != 0;
}

/* Firmware, plant and sensors up to device time target_us (or the end of the pass that reaches it), or
 * with EMASS_SITL_STOP_ON_TX (1) in flags until the end of the first window that sent bytes. Returns 1 if
 * it stopped because bytes are waiting, else 0. */
int32_t emass_cosim_run(emass_cosim *c, uint64_t target_us, uint32_t flags) {
    while (c->us < target_us) {
        uint64_t span = resting_under_same_coils(c) ? c->idle_us : c->step_us;
        uint64_t end = c->us + span < target_us ? c->us + span : target_us;
        if (c->imu) {
            uint64_t read = unwrap(c, c->ops.next_accel_us(c->fw));
            if (read > c->us && read < end) end = read;
        }
        if (window(c, end, flags) && (flags & 1u)) return 1;
    }
    return 0;
}

/* The mechanism in lockstep (plant.c): coil currents in, time advanced, gate edges, tilt and coil
 * temperatures out. Caller-owned memory, no heap; the caller (plant.py) fills the configuration fields and
 * the initial state, then calls em_plant_init. ctypes mirrors em_plant in plant.py and checks its size. */
#ifndef EM_PLANT_H
#define EM_PLANT_H

#include "kernel.h"

#define EM_PLANT_MAX_SUB 64   /* kernel sub-steps per call chunk (the record buffer) */
#define EM_PLANT_EDGES 256    /* gate edges found but not yet due (latency) */

typedef struct {
    double t_s;       /* reported time: true crossing + latency + jitter */
    double true_t_s;  /* when the magnet body reached / left the beam */
    int32_t gate;     /* 0-based */
    int32_t blocked;  /* 1: the beam became blocked */
    int32_t magnet;   /* 0-based magnet that caused it */
    int32_t pad;
} em_gate_edge;

typedef struct {
    /* ---- configuration (set by the caller) */
    const em_tables *T;
    em_run run;                 /* LAW_EXTERNAL, 2 magnets, the mechanism; dt, n_steps, record set per call */
    double h_max_s;             /* longest kernel sub-step (simulation.dt_s) */
    int32_t ideal_source;       /* 1: drive.electrical = "ideal", 0: the RL coil of eq. 9 */
    int32_t unidirectional;     /* currents clipped to >= 0 */
    double i_max_a;
    double gate_deg[EM_MAX_COILS];
    double half_arc_deg;        /* half the magnet body's arc */
    double gate_latency_s, gate_jitter_s;
    double imu_noise_deg, imu_bias_deg[2];
    double ambient_c, rth_k_per_w, tau_s, coil_r0_ohm, copper_coeff_per_k;
    double pivot_l_m, g_m_s2, tilt_zeta, mr_over_hanging_m;  /* m r / hanging mass */
    uint64_t seed;
    /* ---- state */
    em_state st;
    double currents_a[EM_MAX_COILS];
    double temps_c[EM_MAX_COILS];
    double theta[2], omega[2];  /* roll, pitch (rad, rad/s) */
    int32_t cover[2];           /* the gate each magnet covers, -1 none */
    uint64_t blocked_true, blocked_seen;
    uint64_t rng;
    int32_t n_pending;
    int32_t hot;                /* some coil is not at ambient */
    em_gate_edge pending[EM_PLANT_EDGES];
    double rec[EM_PLANT_MAX_SUB * (EM_REC_FIXED + EM_MAX_COILS)];
} em_plant;

int32_t em_plant_sizeof(void);
void em_plant_init(em_plant *P);
/* All currents (A, signed), clipped as the driver would; 0 if a value is not finite (then all coils off). */
int32_t em_plant_set_currents(em_plant *P, const double *currents_a);
/* Coil outputs as switches: energised coils carry +on_a, or -on_a where `negative` has the bit. */
void em_plant_set_outputs(em_plant *P, uint32_t energised, uint32_t negative, double on_a);
/* Advance dt_s with the currents held; the edges that fall due in it go to `out` (at most cap, in time
 * order); returns their number, or -1 if dt_s is not a finite number >= 0 (then all coils off). */
int32_t em_plant_advance(em_plant *P, double dt_s, em_gate_edge *out, int32_t cap);
/* Magnet angles (deg, [0, 360)) and velocities (deg/s). */
void em_plant_angles(const em_plant *P, double angle_deg[2], double velocity_deg_s[2]);
/* Tilt (roll, pitch) in degrees; with noisy = 1 as the IMU reads it (bias + seeded noise). */
void em_plant_tilt(em_plant *P, double out_deg[2], int32_t noisy);
int32_t em_plant_resting(const em_plant *P);

#endif /* EM_PLANT_H */

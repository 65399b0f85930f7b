/* The C integrator's structs and entry points (kernel.c), shared with the lockstep plant (plant.c).
 * ctypes mirrors them in kernel.py and checks their sizes at load. */
#ifndef EM_KERNEL_H
#define EM_KERNEL_H

#include <math.h>
#include <stdint.h>
#include <string.h>

#define EM_MAX_COILS 64
#define EM_MAX_SET 64

enum { LAW_EXTERNAL = 0, LAW_EQ11 = 1, LAW_EQ12 = 2, LAW_EQ13 = 3, LAW_STEPPING = 4, LAW_IMPROVED = 5 };
enum { COUPLING_MACHINE = 0, COUPLING_PAPER = 1 };
enum { DRIVER_BIDIRECTIONAL = 0, DRIVER_UNIDIRECTIONAL = 1 };

typedef struct {
    const double *f;      /* f(z) N/A for a +1 magnet, uniform grid */
    int32_t nf;
    double f_z0, f_dz, f_inv_dz;
    const double *fr;     /* F_r(d) N, positive = apart, uniform grid from contact */
    int32_t nr;
    double r_d0, r_dd, r_inv_dd;
    double support_m;
    int32_t n_coils;
    double pitch_m, circ_m, radius_m, inv_pitch;
} em_tables;

typedef struct {
    /* mechanics */
    double mass_kg, mu, mu_static_ratio, b, g, force_scale, clearance_m, magnet_length_m;
    int32_t n_magnets;    /* 1 (single-coil tests) or 2 */
    int32_t polarity[2];
    /* drive */
    double i_max;
    int32_t coupling, driver, electrical;
    double coil_r_ohm[EM_MAX_COILS];
    double coil_r_nominal_ohm, coil_l_h, supply_v, switch_drop_v;
    /* law */
    int32_t law;
    int32_t set_len[2];
    int32_t set[2][EM_MAX_SET];
    double target_m[2];
    double travel_dir[2];      /* +1 / -1: direction from the start to the target (overshoot measure) */
    double dead_band_m;
    double dwell_s;
    double brake_decel_m_s2;   /* improved: assumed braking capability (conservative) */
    double switch_ahead_m;     /* improved: a coil drives only while its centre is farther than this */
    double hold_enter_m, hold_enter_v, hold_exit_m;
    double ext_current[EM_MAX_COILS];
    /* integration */
    double dt;
    int64_t n_steps;
    double settle_tol_m;
    int32_t record_every;      /* 0 = no record */
    double hold_current_a;     /* improved: current of the holding coil (thermal limit, not i_max) */
    int32_t no_fast_forward;   /* 1: integrate every step even at a fixed point (for tests) */
} em_run;

typedef struct {
    double t;
    double s[2], v[2];
    double i[EM_MAX_COILS];    /* actual coil currents (RL state; = command for the ideal source) */
    int32_t holding[2];
    int32_t stuck[2];
    double last_out_t[2];
    double max_overshoot_m[2];
    int64_t contacts;
} em_state;

/* One record row: t, s[2], v[2], a[2], F_coil[2], F_fric[2], F_damp[2], F_rep[2], F_N[2], i[n_coils] */
#define EM_REC_FIXED 17

int32_t em_record_width(const em_tables *T);
int64_t em_simulate(const em_tables *T, const em_run *R, em_state *S, double *rec, int64_t rec_rows);

#endif /* EM_KERNEL_H */

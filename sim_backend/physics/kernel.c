/* Fixed-step integrator of the E-MASS mechanism (paper eqs. 3-7, 9-13) and its control laws on true positions.
 *
 * The laws here (eqs. 11-13, the Section 6 stepping, the improved law) exist for the physics study only:
 * `emass sim reproduce` (the paper's Sections 3.3-3.4 on true positions) and the physics benchmarks. The
 * coil driver's laws, on gate estimates, are the firmware's (firmware_arduino/core/fw_laws.cpp), which
 * sim:// and emu:// run; LAW_EXTERNAL is how they drive this integrator (Plant).
 *
 * Built at run time by emass.sim_backend.physics.kernel (cc -O3 -shared) and called through ctypes; the
 * Python side owns all parameters (config.py) and tables (forces.py). Positions are arc lengths s (m) along
 * the circle of radius r, unwrapped (they may leave [0, 2 pi r)); every coil/target comparison wraps.
 *
 * One step of length dt for each magnet j (semi-implicit Euler with Moreau-type stick-slip):
 *   F_app = F_coils + F_rep                 (eq. 10 summed over the coils within the profile's support;
 *                                            repulsion F_r from both arcs of the closed tube)
 *   F_N   = sqrt((m g)^2 + (m v^2 / (r + r'))^2),  r' = (r_p - r_m) sin(atan(F_c / F_g))   (eqs. 4-7)
 *   v*    = (v + dt F_app / m) / (1 + dt b / m)      (viscous term implicit: stable for any b)
 *   friction impulse J = mu F_N dt: if |v*| <= J / m' the magnet stops (v = 0) within the step, else
 *   v = v* - sign(v*) J / m'; a magnet at rest stays at rest while |F_app| <= mu_s F_N (eq. 3, no chatter).
 *   s    += dt v
 * Contact (centres closer than a magnet length): perfectly inelastic, momentum conserving.
 */
#include "kernel.h"


/* x wrapped into [-period/2, period/2); loops instead of fmod (hot path, |x| is rarely > one period) */
static double wrap(double x, double period) {
    double half = 0.5 * period;
    while (x >= half) x -= period;
    while (x < -half) x += period;
    return x;
}

/* floor for the hot path (libm's floor is a call without SSE4.1) */
static int32_t ifloor(double x) {
    int32_t i = (int32_t)x;
    return (x < (double)i) ? i - 1 : i;
}

static int32_t mod_coil(int32_t k, int32_t n) {
    while (k >= n) k -= n;
    while (k < 0) k += n;
    return k;
}

static double f_lookup(const em_tables *T, double z) {
    if (z <= -T->support_m || z >= T->support_m) return 0.0;
    double u = (z - T->f_z0) * T->f_inv_dz;
    int32_t k = (int32_t)u;
    if (k < 0) return 0.0;
    if (k >= T->nf - 1) return 0.0;
    double w = u - k;
    return T->f[k] * (1.0 - w) + T->f[k + 1] * w;
}

static double fr_lookup(const em_tables *T, double d) {
    double u = (d - T->r_d0) * T->r_inv_dd;
    if (u <= 0) return T->fr[0];
    int32_t k = (int32_t)u;
    if (k >= T->nr - 1) return 0.0;
    double w = u - k;
    return T->fr[k] * (1.0 - w) + T->fr[k + 1] * w;
}

static double coil_centre(const em_tables *T, int32_t c) { return c * T->pitch_m; }

/* The coils a law asked for in this step (so that clearing and combining touch only those, not all 32). */
typedef struct {
    int32_t n;
    int32_t c[EM_MAX_COILS];
} em_active;

typedef double em_req[2][EM_MAX_COILS];

static void put(em_req req, em_active *A, int j, int32_t c, double i) {
    if (req[0][c] == 0.0 && req[1][c] == 0.0 && i != 0.0) A->c[A->n++] = c;
    req[j][c] = i;
}

/* ------------------------------------------------------------------ control laws
 * Each law writes req[j][c] >= 0: the current (A) with which coil c should attract magnet j.
 * Laws see positions as arc lengths; eqs. 11-13 compare angles, which is the same (Section 3.3.1 converts).
 * Comparisons "phi_m < phi_c" are made on wrapped differences so that they hold across 0/360 deg.
 */

/* eq. 11: i = i_max while phi_m < phi_c (single coil, increasing direction). */
static void law_eq11(const em_tables *T, const em_run *R, const double *s, em_req req, em_active *A) {
    for (int j = 0; j < R->n_magnets; j++)
        for (int n = 0; n < R->set_len[j]; n++) {
            int32_t c = R->set[j][n];
            if (wrap(s[j] - coil_centre(T, c), T->circ_m) < 0) put(req, A, j, c, R->i_max);
        }
}

/* eq. 12: i = i_max outside the dead band +-delta around the coil centre. */
static void law_eq12(const em_tables *T, const em_run *R, const double *s, em_req req, em_active *A) {
    for (int j = 0; j < R->n_magnets; j++)
        for (int n = 0; n < R->set_len[j]; n++) {
            int32_t c = R->set[j][n];
            double e = wrap(s[j] - coil_centre(T, c), T->circ_m);
            if (e < -R->dead_band_m || e > R->dead_band_m) put(req, A, j, c, R->i_max);
        }
}

/* eq. 13: on if (phi_m < phi_c and phi_m < phi_d - delta) or (phi_m > phi_c and phi_m > phi_d + delta). */
static void law_eq13(const em_tables *T, const em_run *R, const double *s, em_req req, em_active *A) {
    for (int j = 0; j < R->n_magnets; j++) {
        double ed = wrap(s[j] - R->target_m[j], T->circ_m);
        for (int n = 0; n < R->set_len[j]; n++) {
            int32_t c = R->set[j][n];
            double ec = wrap(s[j] - coil_centre(T, c), T->circ_m);
            if ((ec < 0 && ed < -R->dead_band_m) || (ec > 0 && ed > R->dead_band_m)) put(req, A, j, c, R->i_max);
        }
    }
}

/* Section 6 stepping: coil set[n] is powered alone during [n dwell, (n+1) dwell); the last one then stays
 * on (holding), as the prototype ends with its target coil energised. */
static void law_stepping(const em_run *R, double t, em_req req, em_active *A) {
    for (int j = 0; j < R->n_magnets; j++) {
        if (R->set_len[j] == 0) continue;
        int64_t n = (int64_t)(t / R->dwell_s);
        if (n >= R->set_len[j]) n = R->set_len[j] - 1;
        put(req, A, j, R->set[j][n], R->i_max);
    }
}

/* Improved law (ours): switching-curve bang-bang with coil commutation, then a holding coil.
 *   e = target - s (wrapped), u = sign(e). Desired force sign:
 *     sigma = u   while the magnet moves away from the target or v^2 < 2 a_b |e| (below the braking curve),
 *     sigma = -u  otherwise (brake).
 *   The force of sign sigma comes from the (up to) two nearest coils whose centres lie in direction sigma
 *   at more than switch_ahead_m from the magnet, at i_max (a coil pulls the magnet towards its centre).
 *   Hold: once |e| < hold_enter_m and |v| < hold_enter_v, only the target coil is on, at hold_current_a
 *   (4 A: a coil can carry it continuously); its restoring force (~0.07 N at 1 mm) holds the magnet against
 *   the other magnet's repulsion (0.026 N at 45 deg) and friction; leave hold if |e| > hold_exit_m.
 * a_b is set below the smallest braking force the commutation gives (with force scale 0.7 and friction 0),
 * which bounds the overshoot for a +-30% error in force scale and friction. */
static void law_improved(const em_tables *T, const em_run *R, em_state *S, em_req req, em_active *A) {
    for (int j = 0; j < R->n_magnets; j++) {
        double e = wrap(R->target_m[j] - S->s[j], T->circ_m);
        double v = S->v[j];
        double ae = fabs(e);
        if (S->holding[j]) {
            if (ae > R->hold_exit_m) S->holding[j] = 0;
        } else if (ae < R->hold_enter_m && fabs(v) < R->hold_enter_v) {
            S->holding[j] = 1;
        }
        /* A magnet that a switched-on coil repels (polarity -1 on unidirectional switches) is driven by
         * pushing: the coils behind it in the wanted direction, and held by the target's two neighbours. */
        int pushed = R->driver == DRIVER_UNIDIRECTIONAL && R->coupling == COUPLING_MACHINE && R->polarity[j] < 0;
        if (S->holding[j]) {
            int32_t c = ifloor(R->target_m[j] * T->inv_pitch + 0.5);
            if (pushed) {
                put(req, A, j, mod_coil(c - 1, T->n_coils), R->hold_current_a);
                put(req, A, j, mod_coil(c + 1, T->n_coils), R->hold_current_a);
            } else {
                put(req, A, j, mod_coil(c, T->n_coils), R->hold_current_a);
            }
            continue;
        }
        double u = e >= 0 ? 1.0 : -1.0;
        double sigma = (v * u < 0 || v * v < 2.0 * R->brake_decel_m_s2 * ae) ? u : -u;
        /* nearest coil strictly beyond switch_ahead_m in direction side: sigma (pull) or -sigma (push) */
        double side = pushed ? -sigma : sigma;
        double x = S->s[j] * T->inv_pitch;
        double w = R->switch_ahead_m * T->inv_pitch;
        int32_t k;
        if (side > 0) k = ifloor(x + w) + 1;
        else k = -ifloor(-(x - w)) - 1; /* ceil(x - w) - 1 */
        for (int m = 0; m < 2; m++) {
            int32_t c = k + (side > 0 ? m : -m);
            c = mod_coil(c, T->n_coils);
            put(req, A, j, c, R->i_max);
        }
    }
}

/* Per-magnet requests -> the 32 coil commands, per coupling and driver. */
static void combine(const em_tables *T, const em_run *R, em_req req, double *cmd) {
    int n = T->n_coils;
    for (int c = 0; c < n; c++) {
        double x;
        if (R->driver == DRIVER_UNIDIRECTIONAL) {
            /* a switch can only turn the coil on: whatever the magnet's polarity */
            x = req[0][c] + (R->n_magnets > 1 ? req[1][c] : 0.0);
            if (x > R->i_max) x = R->i_max;
        } else {
            x = R->polarity[0] * req[0][c] + (R->n_magnets > 1 ? R->polarity[1] * req[1][c] : 0.0);
            if (x > R->i_max) x = R->i_max;
            if (x < -R->i_max) x = -R->i_max;
        }
        cmd[c] = x;
    }
}

static void clip_external(const em_tables *T, const em_run *R, double *cmd) {
    for (int c = 0; c < T->n_coils; c++) {
        double x = R->ext_current[c];
        double lo = R->driver == DRIVER_UNIDIRECTIONAL ? 0.0 : -R->i_max;
        if (x > R->i_max) x = R->i_max;
        if (x < lo) x = lo;
        cmd[c] = x;
    }
}

/* Force of the coils on magnet j: eq. 10 summed over the coils within the support. */
static double coil_force(const em_tables *T, const em_run *R, const em_state *S, em_req req,
                         const em_active *A, int j) {
    int n = T->n_coils;
    double s = S->s[j];
    double p = R->coupling == COUPLING_PAPER ? 1.0 : (double)R->polarity[j];
    if (A) {
        /* a law energised only the coils in A (and the ideal source carries exactly those): visit them */
        const double *cur = R->coupling == COUPLING_PAPER ? req[j] : S->i;
        double F = 0.0;
        for (int k = 0; k < A->n; k++) {
            int32_t c = A->c[k];
            double i = cur[c];
            if (i != 0.0) F += i * f_lookup(T, wrap(s - c * T->pitch_m, T->circ_m));
        }
        return F * p * R->force_scale;
    }
    double x = s * T->inv_pitch;
    double w = T->support_m * T->inv_pitch;
    int32_t klo = ifloor(x - w) + 1, khi = ifloor(x + w); /* the coils whose centres are within the support */
    const double *cur = (R->coupling == COUPLING_PAPER && R->law != LAW_EXTERNAL) ? req[j] : S->i;
    double F = 0.0;
    int32_t c = mod_coil(klo, n);
    for (int32_t k = klo; k <= khi; k++) {
        double i = cur[c];
        if (i != 0.0) F += i * f_lookup(T, s - k * T->pitch_m);
        if (++c == n) c = 0;
    }
    return F * p * R->force_scale;
}

/* Motional EMF of each coil from the moving magnets (the magnet's own flux linkage: e = p f(z) v); eq. 9's
 * i dL/dz term is negligible for NdFeB (mu_r ~ 1.05) and is not modelled. */
static void back_emf(const em_tables *T, const em_run *R, const em_state *S, double *emf) {
    int n = T->n_coils;
    memset(emf, 0, sizeof(double) * n);
    int32_t span = (int32_t)(T->support_m / T->pitch_m) + 1;
    for (int j = 0; j < R->n_magnets; j++) {
        int32_t kc = ifloor(S->s[j] * T->inv_pitch + 0.5);
        for (int32_t k = kc - span; k <= kc + span; k++) {
            int32_t c = mod_coil(k, n);
            emf[c] += R->polarity[j] * R->force_scale * f_lookup(T, S->s[j] - k * T->pitch_m) * S->v[j];
        }
    }
}

static void run_law(const em_tables *T, const em_run *R, em_state *S, em_req req, em_active *A) {
    switch (R->law) {
    case LAW_EQ11: law_eq11(T, R, S->s, req, A); break;
    case LAW_EQ12: law_eq12(T, R, S->s, req, A); break;
    case LAW_EQ13: law_eq13(T, R, S->s, req, A); break;
    case LAW_STEPPING: law_stepping(R, S->t, req, A); break;
    case LAW_IMPROVED: law_improved(T, R, S, req, A); break;
    default: break;
    }
}

/* Coil current of coil c from the requests, per coupling and driver (see combine). */
static double combined(const em_run *R, em_req req, int32_t c) {
    double x;
    if (R->coupling == COUPLING_PAPER) return req[0][c] > req[1][c] ? req[0][c] : req[1][c]; /* for the record */
    if (R->driver == DRIVER_UNIDIRECTIONAL) {
        x = req[0][c] + req[1][c];
        if (x > R->i_max) x = R->i_max;
    } else {
        x = R->polarity[0] * req[0][c] + R->polarity[1] * req[1][c];
        if (x > R->i_max) x = R->i_max;
        if (x < -R->i_max) x = -R->i_max;
    }
    return x;
}

/* One integration step. req and the active lists persist across steps: req holds zeros except for the
 * coils in A (this step's requests, cleared at the end); prev holds the coils energised in the last step. */
static void step(const em_tables *T, const em_run *R, em_state *S, double *rec, em_req req, em_active *A,
                 em_active *prev) {
    int n = T->n_coils;
    int nm = R->n_magnets;
    double dt = R->dt;
    A->n = 0;
    run_law(T, R, S, req, A);

    if (R->law == LAW_EXTERNAL || R->electrical == 1) {
        double cmd[EM_MAX_COILS];
        if (R->law == LAW_EXTERNAL) clip_external(T, R, cmd);
        else {
            for (int c = 0; c < n; c++) cmd[c] = 0.0;
            for (int k = 0; k < A->n; k++) cmd[A->c[k]] = combined(R, req, A->c[k]);
        }
        if (R->electrical == 1 && (R->coupling == COUPLING_MACHINE || R->law == LAW_EXTERNAL)) {
            double emf[EM_MAX_COILS];
            back_emf(T, R, S, emf);
            double vmax = R->supply_v - R->switch_drop_v;
            for (int c = 0; c < n; c++) {
                /* open-loop PWM: duty from the commanded current at the nominal (cold) resistance */
                double duty = cmd[c] * R->coil_r_nominal_ohm / vmax;
                if (duty > 1.0) duty = 1.0;
                if (duty < -1.0) duty = -1.0;
                double ur = duty * vmax - emf[c];
                double rr = R->coil_r_ohm[c];
                double iss = ur / rr;
                double k = exp(-rr * dt / R->coil_l_h);
                double inew = iss + (S->i[c] - iss) * k;
                /* unidirectional: the freewheel diode stops the current at zero */
                if (R->driver == DRIVER_UNIDIRECTIONAL && inew < 0) inew = 0;
                S->i[c] = inew;
            }
        } else {
            memcpy(S->i, cmd, sizeof(double) * n);
        }
    } else {
        /* ideal source: only the coils switched in the last step or in this one change */
        for (int k = 0; k < prev->n; k++) S->i[prev->c[k]] = 0.0;
        for (int k = 0; k < A->n; k++) S->i[A->c[k]] = combined(R, req, A->c[k]);
        prev->n = A->n;
        memcpy(prev->c, A->c, sizeof(int32_t) * A->n);
    }

    double Fr[2] = {0, 0};
    if (nm == 2) {
        double dfwd = wrap(S->s[1] - S->s[0], T->circ_m);
        if (dfwd < 0) dfwd += T->circ_m;
        double dback = T->circ_m - dfwd;
        Fr[0] = fr_lookup(T, dback) - fr_lookup(T, dfwd);
        Fr[1] = -Fr[0];
    }
    double m = R->mass_kg;
    double Fg = m * R->g;
    double inv_m = 1.0 / m;
    /* with a law on the ideal source, the energised coils are exactly A: fewer than the support's 7? */
    int few = R->law != LAW_EXTERNAL && R->electrical == 0 && A->n <= 6;
    double snew[2] = {S->s[0], S->s[1]};
    double inv_denom = 1.0 / (1.0 + dt * R->b * inv_m);
    double out_a[2] = {0, 0}, out_fc[2] = {0, 0}, out_ff[2] = {0, 0}, out_fd[2] = {0, 0}, out_fn[2] = {0, 0};
    for (int j = 0; j < nm; j++) {
        double Fc = coil_force(T, R, S, req, few ? A : 0, j);
        double Fapp = Fc + Fr[j];
        double v = S->v[j];
        double FN = Fg;
        if (v != 0.0) {
            /* eq. 7 with sin(atan(x)) = x / sqrt(1 + x^2); F_c first on r, then on r + r' (eq. 5) */
            double Fcen = m * v * v / T->radius_m;
            double rprime = R->clearance_m * Fcen / sqrt(Fg * Fg + Fcen * Fcen);
            Fcen = m * v * v / (T->radius_m + rprime);
            FN = sqrt(Fg * Fg + Fcen * Fcen);
        }
        double vfree = (v + dt * Fapp * inv_m) * inv_denom;
        double J = R->mu * FN * dt * inv_m * inv_denom; /* velocity the friction can remove in this step */
        double vnew;
        if (S->stuck[j] && fabs(Fapp) <= R->mu * R->mu_static_ratio * FN) {
            vnew = 0.0;
        } else if (fabs(vfree) <= J) {
            vnew = 0.0;
        } else {
            vnew = vfree - (vfree > 0 ? J : -J);
        }
        S->stuck[j] = vnew == 0.0;
        if (rec) {
            out_a[j] = (vnew - v) / dt;
            out_fc[j] = Fc;
            out_ff[j] = (vnew - vfree) * m / (inv_denom * dt); /* the friction force actually applied */
            out_fd[j] = -R->b * vnew;
            out_fn[j] = FN;
        }
        S->v[j] = vnew;
        snew[j] = S->s[j] + dt * vnew;
        S->s[j] = snew[j];
    }
    if (nm == 2) {
        /* from the locals: reloading S->s as a pair right after the scalar stores stalls the CPU */
        double dfwd = wrap(snew[1] - snew[0], T->circ_m);
        if (dfwd < 0) dfwd += T->circ_m;
        double dback = T->circ_m - dfwd;
        double L = R->magnet_length_m;
        if (dfwd < L || dback < L) {
            double push = dfwd < L ? (L - dfwd) : -(L - dback);
            S->s[0] -= 0.5 * push;
            S->s[1] += 0.5 * push;
            double vm = 0.5 * (S->v[0] + S->v[1]);
            S->v[0] = S->v[1] = vm;
            S->contacts++;
        }
    }
    double t_prev = S->t;
    S->t += dt;
    for (int j = 0; j < nm; j++) {
        double e = fabs(wrap(S->s[j] - R->target_m[j], T->circ_m));
        if (e > R->settle_tol_m) {
            S->last_out_t[j] = S->t;
        } else if (S->last_out_t[j] == t_prev) {
            /* left the band during this step: interpolate the crossing */
            double e0 = fabs(wrap(S->s[j] - dt * S->v[j] - R->target_m[j], T->circ_m));
            if (e0 > e) S->last_out_t[j] = t_prev + dt * (e0 - R->settle_tol_m) / (e0 - e);
        }
        /* overshoot: how far the magnet went past its target in its direction of travel */
        double past = R->travel_dir[j] * wrap(S->s[j] - R->target_m[j], T->circ_m);
        if (past > S->max_overshoot_m[j]) S->max_overshoot_m[j] = past;
    }
    for (int k = 0; k < A->n; k++) req[0][A->c[k]] = req[1][A->c[k]] = 0.0;
    if (rec) {
        rec[0] = S->t;
        for (int j = 0; j < 2; j++) {
            rec[1 + j] = S->s[j];
            rec[3 + j] = S->v[j];
            rec[5 + j] = out_a[j];
            rec[7 + j] = out_fc[j];
            rec[9 + j] = out_ff[j];
            rec[11 + j] = out_fd[j];
            rec[13 + j] = Fr[j];
            rec[15 + j] = out_fn[j];
        }
        for (int c = 0; c < n; c++) rec[EM_REC_FIXED + c] = S->i[c];
    }
}

int32_t em_record_width(const em_tables *T) { return EM_REC_FIXED + T->n_coils; }
int32_t em_sizeof_run(void) { return (int32_t)sizeof(em_run); }
int32_t em_sizeof_state(void) { return (int32_t)sizeof(em_state); }
int32_t em_sizeof_tables(void) { return (int32_t)sizeof(em_tables); }

/* Advance one run by R->n_steps; record every R->record_every steps into rec (may be NULL).
 * Returns the number of rows recorded. */
int64_t em_simulate(const em_tables *T, const em_run *R, em_state *S, double *rec, int64_t rec_rows) {
    int64_t rows = 0;
    int w = EM_REC_FIXED + T->n_coils;
    em_req req;
    em_active A, prev;
    memset(req, 0, sizeof(req));
    A.n = 0;
    prev.n = 0;
    for (int c = 0; c < T->n_coils; c++) /* currents left on by a previous call */
        if (S->i[c] != 0.0) prev.c[prev.n++] = c;
    /* Fixed point: once a step leaves both magnets at rest where they were, with the same hold flags, the
     * next step computes exactly the same (the law is a function of s, v and the flags; the ideal source
     * carries what the law asks; a magnet at rest stays at rest), and so does every later one. Then only
     * time moves: it is advanced step by step (the same additions) without the physics. Not for the
     * stepping law (it reads t), the RL coil (currents keep changing) or recorded runs. */
    int can_ff = !rec && R->law != LAW_STEPPING && R->electrical == 0 && !R->no_fast_forward;
    for (int64_t k = 0; k < R->n_steps; k++) {
        int want = rec && R->record_every > 0 && (k % R->record_every) == R->record_every - 1 && rows < rec_rows;
        double s0 = S->s[0], s1 = S->s[1];
        int32_t h0 = S->holding[0], h1 = S->holding[1];
        int was_rest = S->v[0] == 0.0 && S->v[1] == 0.0;
        step(T, R, S, want ? rec + rows * w : 0, req, &A, &prev);
        if (want) rows++;
        if (can_ff && was_rest && S->v[0] == 0.0 && S->v[1] == 0.0 && S->s[0] == s0 && S->s[1] == s1 &&
            S->holding[0] == h0 && S->holding[1] == h1) {
            int out[2];
            for (int j = 0; j < 2; j++)
                out[j] = j < R->n_magnets &&
                         fabs(wrap(S->s[j] - R->target_m[j], T->circ_m)) > R->settle_tol_m;
            for (int64_t r = k + 1; r < R->n_steps; r++) S->t += R->dt;
            for (int j = 0; j < 2; j++)
                if (out[j]) S->last_out_t[j] = S->t;
            break;
        }
    }
    return rows;
}

/* A batch of independent runs (parameter variants), no records. */
void em_simulate_batch(const em_tables *T, const em_run *runs, em_state *states, int64_t n_runs) {
    for (int64_t r = 0; r < n_runs; r++) em_simulate(T, &runs[r], &states[r], 0, 0);
}

/* The laws alone (for the simulated driver and firmware cross-checks): coil commands for given positions. */
void em_law_commands(const em_tables *T, const em_run *R, em_state *S, double *cmd) {
    em_req req;
    em_active A;
    memset(req, 0, sizeof(req));
    A.n = 0;
    run_law(T, R, S, req, &A);
    combine(T, R, req, cmd);
}

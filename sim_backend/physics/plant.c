/* The mechanism in lockstep for the simulated coil driver (plant.h): the integrator of kernel.c with the
 * currents held, plus what the rig's sensors see of it.
 *
 * Each em_plant_advance runs the kernel on sub-steps of at most h_max_s and, on every sub-step:
 *  - gates (ARCHITECTURE.md): gate g at g * pitch + pitch / 2 is blocked while a magnet body covers its
 *    beam; a magnet can cover only the gate nearest to it (the body is shorter than half the pitch).
 *    Where a sub-step changes a gate, the crossing is interpolated linearly on the magnet's margin to the
 *    beam, then reported after the latency plus a seeded uniform jitter;
 *  - tilt of the hanging prototype (Section 6), in each axis a damped pendulum about a pivot l above the
 *    neutral CoG: theta'' = -(g / l)(sin theta - (c / l) cos theta) - 2 zeta omega0 theta', c the CoG
 *    offset of eqs. 1-2 with the hanging mass (semi-implicit Euler);
 *  - coil temperatures, per kernel call: the exact exponential towards ambient + I^2 R R_th for the mean
 *    I^2 of the call, R at the start temperature (copper's coefficient); the RL coil (eq. 9) reads R.
 * Results depend only on the configuration, the seed and the sequence of calls.
 */
#include "plant.h"

static const double DEG_PER_RAD = 57.29577951308232;

int32_t em_plant_sizeof(void) { return (int32_t)sizeof(em_plant); }

/* splitmix64: small, seedable, the same on every machine */
static uint64_t next_u64(em_plant *P) {
    uint64_t z = (P->rng += 0x9E3779B97F4A7C15ull);
    z = (z ^ (z >> 30)) * 0xBF58476D1CE4E5B9ull;
    z = (z ^ (z >> 27)) * 0x94D049BB133111EBull;
    return z ^ (z >> 31);
}

static double uniform01(em_plant *P) { return (double)(next_u64(P) >> 11) * (1.0 / 9007199254740992.0); }

static double normal(em_plant *P) {
    double u1 = uniform01(P), u2 = uniform01(P);
    return sqrt(-2.0 * log(1.0 - u1)) * cos(6.283185307179586 * u2);
}

/* x mod 360 in [0, 360) */
static double mod360(double x) {
    double r = x - 360.0 * floor(x / 360.0);
    return r >= 360.0 ? r - 360.0 : r;
}

/* (x + 180) mod 360 - 180 */
static double wrap180(double x) { return mod360(x + 180.0) - 180.0; }

static double angle_deg(const em_plant *P, int j) { return mod360(P->st.s[j] / P->T->radius_m * DEG_PER_RAD); }

static int32_t cover_of(const em_plant *P, double a) {
    int32_t n = P->T->n_coils;
    double pitch = 360.0 / n;
    int32_t k = (int32_t)floor(a / pitch) % n;
    if (k < 0) k += n;
    return fabs(wrap180(a - P->gate_deg[k])) < P->half_arc_deg ? k : -1;
}

static uint64_t mask_of(const int32_t cover[2]) {
    uint64_t m = 0;
    for (int j = 0; j < 2; j++)
        if (cover[j] >= 0) m |= 1ull << cover[j];
    return m;
}

static void offsets(const em_plant *P, const double a_deg[2], double off[2]) {
    double a0 = a_deg[0] / DEG_PER_RAD, a1 = a_deg[1] / DEG_PER_RAD;
    off[0] = P->mr_over_hanging_m * (cos(a0) + cos(a1)); /* roll <- y_c */
    off[1] = P->mr_over_hanging_m * (sin(a0) + sin(a1)); /* pitch <- x_c */
}

void em_plant_init(em_plant *P) {
    P->rng = P->seed;
    P->n_pending = 0;
    P->hot = 0;
    for (int c = 0; c < EM_MAX_COILS; c++) {
        P->temps_c[c] = P->ambient_c;
        P->currents_a[c] = 0.0;
        P->run.ext_current[c] = 0.0;
    }
    double a[2] = {angle_deg(P, 0), angle_deg(P, 1)}, off[2];
    for (int j = 0; j < 2; j++) P->cover[j] = cover_of(P, a[j]);
    P->blocked_true = P->blocked_seen = mask_of(P->cover);
    offsets(P, a, off);
    for (int k = 0; k < 2; k++) {
        P->theta[k] = atan2(off[k], P->pivot_l_m);
        P->omega[k] = 0.0;
    }
}

static void de_energise(em_plant *P) {
    for (int c = 0; c < EM_MAX_COILS; c++) P->currents_a[c] = P->run.ext_current[c] = 0.0;
}

int32_t em_plant_set_currents(em_plant *P, const double *currents_a) {
    int32_t n = P->T->n_coils;
    for (int c = 0; c < n; c++)
        if (!isfinite(currents_a[c])) {
            de_energise(P);
            return 0;
        }
    double lo = P->unidirectional ? 0.0 : -P->i_max_a, hi = P->i_max_a;
    for (int c = 0; c < n; c++) {
        double i = currents_a[c];
        i = i < lo ? lo : (i > hi ? hi : i);
        P->currents_a[c] = P->run.ext_current[c] = i;
    }
    return 1;
}

void em_plant_set_outputs(em_plant *P, uint32_t energised, uint32_t negative, double on_a) {
    double cur[EM_MAX_COILS];
    int32_t n = P->T->n_coils;
    for (int c = 0; c < n; c++)
        cur[c] = (energised >> c & 1u) ? ((negative >> c & 1u) ? -on_a : on_a) : 0.0;
    em_plant_set_currents(P, cur);
}

static void push_edge(em_plant *P, double t_true, int32_t gate, int32_t blocked, int32_t magnet) {
    double jitter = P->gate_jitter_s > 0 ? (2.0 * uniform01(P) - 1.0) * P->gate_jitter_s : 0.0;
    em_gate_edge e = {t_true + P->gate_latency_s + jitter, t_true, gate, blocked, magnet, 0};
    if (P->n_pending >= EM_PLANT_EDGES) return; /* (cannot happen: edges fall due within the latency) */
    int32_t k = P->n_pending++;
    while (k > 0 && P->pending[k - 1].t_s > e.t_s) {
        P->pending[k] = P->pending[k - 1];
        k--;
    }
    P->pending[k] = e;
}

/* The edges between two sub-steps (a0 at t0, a1 at t1) whose coverage differs. */
static void find_edges(em_plant *P, double t0, const double a0[2], double t1, const double a1[2],
                       const int32_t c1[2]) {
    int32_t cand[4] = {P->cover[0], P->cover[1], c1[0], c1[1]};
    double te[4];
    int32_t ge[4], be[4], me[4], ne = 0;
    for (int q = 0; q < 4; q++) {
        int32_t g = cand[q];
        if (g < 0) continue;
        int dup = 0;
        for (int p = 0; p < q; p++) dup |= cand[p] == g;
        if (dup) continue;
        int b0 = P->cover[0] == g || P->cover[1] == g, b1 = c1[0] == g || c1[1] == g;
        if (b0 == b1) continue;
        double m0[2], m1[2];
        for (int j = 0; j < 2; j++) {
            m0[j] = fabs(wrap180(a0[j] - P->gate_deg[g])) - P->half_arc_deg;
            m1[j] = fabs(wrap180(a1[j] - P->gate_deg[g])) - P->half_arc_deg;
        }
        int j = -1;
        for (int k = 0; k < 2 && j < 0; k++)
            if ((m0[k] > 0) - (m0[k] < 0) != (m1[k] > 0) - (m1[k] < 0)) j = k;
        if (j < 0) j = fabs(m1[1]) < fabs(m1[0]) ? 1 : 0;
        double w = m0[j] != m1[j] ? m0[j] / (m0[j] - m1[j]) : 1.0;
        /* in time order (insertion: at most four) */
        double t = t0 + w * (t1 - t0);
        int k = ne++;
        while (k > 0 && te[k - 1] > t) {
            te[k] = te[k - 1], ge[k] = ge[k - 1], be[k] = be[k - 1], me[k] = me[k - 1];
            k--;
        }
        te[k] = t, ge[k] = g, be[k] = b1, me[k] = j;
    }
    for (int k = 0; k < ne; k++) push_edge(P, te[k], ge[k], be[k], me[k]);
}

static void update_temperatures(em_plant *P, int64_t rows, double dur_s) {
    int32_t n = P->T->n_coils, w = EM_REC_FIXED + n;
    int any = 0;
    for (int c = 0; c < n && !any; c++) any = P->currents_a[c] != 0.0 || P->st.i[c] != 0.0;
    if (!any && !P->hot) return;
    double decay = exp(-dur_s / P->tau_s);
    int hot = 0;
    for (int c = 0; c < n; c++) {
        double acc = 0.0;
        for (int64_t r = 0; r < rows; r++) {
            double i = P->rec[r * w + EM_REC_FIXED + c];
            acc += i * i;
        }
        double t_old = P->temps_c[c];
        if (acc == 0.0 && t_old == P->ambient_c) continue;
        double res = P->coil_r0_ohm * (1.0 + P->copper_coeff_per_k * (t_old - 25.0));
        double t_ss = P->ambient_c + acc / (double)rows * res * P->rth_k_per_w;
        P->temps_c[c] = t_ss + (t_old - t_ss) * decay;
        hot |= P->temps_c[c] != P->ambient_c;
    }
    P->hot = hot;
}

static void integrate(em_plant *P, double dt_s) {
    int64_t n = (int64_t)ceil(dt_s / P->h_max_s - 1e-9);
    if (n < 1) n = 1;
    double h = dt_s / (double)n;
    int32_t nc = P->T->n_coils, w = EM_REC_FIXED + nc;
    double kk = P->g_m_s2 / P->pivot_l_m, inv_l = 1.0 / P->pivot_l_m;
    double damp = 2.0 * P->tilt_zeta * sqrt(kk);
    while (n > 0) {
        int64_t m = n < EM_PLANT_MAX_SUB ? n : EM_PLANT_MAX_SUB;
        n -= m;
        P->run.dt = h;
        P->run.n_steps = m;
        P->run.record_every = 1;
        if (!P->ideal_source)
            for (int c = 0; c < nc; c++)
                P->run.coil_r_ohm[c] = P->coil_r0_ohm * (1.0 + P->copper_coeff_per_k * (P->temps_c[c] - 25.0));
        double t0 = P->st.t;
        double a0[2] = {angle_deg(P, 0), angle_deg(P, 1)};
        int64_t rows = em_simulate(P->T, &P->run, &P->st, P->rec, m);
        for (int64_t r = 0; r < rows; r++) {
            const double *row = P->rec + r * w;
            double t1 = row[0];
            double a1[2], off[2];
            int32_t c1[2];
            for (int j = 0; j < 2; j++) {
                a1[j] = mod360(row[1 + j] / P->T->radius_m * DEG_PER_RAD);
                c1[j] = cover_of(P, a1[j]);
            }
            if (c1[0] != P->cover[0] || c1[1] != P->cover[1]) {
                find_edges(P, t0, a0, t1, a1, c1);
                P->cover[0] = c1[0], P->cover[1] = c1[1];
                P->blocked_true = mask_of(c1);
            }
            offsets(P, a1, off);
            for (int k = 0; k < 2; k++) {
                P->omega[k] += h * (-kk * (sin(P->theta[k]) - off[k] * inv_l * cos(P->theta[k])) - damp * P->omega[k]);
                P->theta[k] += h * P->omega[k];
            }
            t0 = t1, a0[0] = a1[0], a0[1] = a1[1];
        }
        update_temperatures(P, rows, (double)rows * h);
    }
}

int32_t em_plant_advance(em_plant *P, double dt_s, em_gate_edge *out, int32_t cap) {
    if (!(isfinite(dt_s) && dt_s >= 0.0)) {
        de_energise(P);
        return -1;
    }
    if (dt_s > 0.0) integrate(P, dt_s);
    double t1 = P->st.t;
    int32_t k = 0;
    while (k < P->n_pending && k < cap && P->pending[k].t_s <= t1) {
        out[k] = P->pending[k];
        if (out[k].blocked)
            P->blocked_seen |= 1ull << out[k].gate;
        else
            P->blocked_seen &= ~(1ull << out[k].gate);
        k++;
    }
    if (k) {
        memmove(P->pending, P->pending + k, (size_t)(P->n_pending - k) * sizeof P->pending[0]);
        P->n_pending -= k;
    }
    return k;
}

void em_plant_angles(const em_plant *P, double angle[2], double velocity[2]) {
    for (int j = 0; j < 2; j++) {
        angle[j] = angle_deg(P, j);
        velocity[j] = P->st.v[j] / P->T->radius_m * DEG_PER_RAD;
    }
}

void em_plant_tilt(em_plant *P, double out_deg[2], int32_t noisy) {
    for (int k = 0; k < 2; k++) {
        out_deg[k] = P->theta[k] * DEG_PER_RAD;
        if (noisy) out_deg[k] += P->imu_bias_deg[k];
    }
    if (noisy && P->imu_noise_deg > 0)
        for (int k = 0; k < 2; k++) out_deg[k] += P->imu_noise_deg * normal(P);
}

int32_t em_plant_resting(const em_plant *P) { return P->st.v[0] == 0.0 && P->st.v[1] == 0.0; }

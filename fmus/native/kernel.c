/*
 * Block-stepping kernel of the co-simulation master (orchestrator/kernel.py loads it).
 *
 * The master (Python, fmpy) loads, instantiates and initialises the units; this file only replaces
 * the per-step loop: it receives fmpy's loaded FMI functions and the instance handles once (a plan,
 * kp_plan) and then takes a block of macro steps per call, writing the held inputs U and the outputs
 * Y of every step into the master's ring of step vectors X = [U, Y] (orchestrator.engine.algorithms.Coupling.X).
 *
 * Every formula is the one of orchestrator/algorithms.py, in the same order of floating-point
 * operations (compiled with -ffp-contract=off, so no fused multiply-add), so both paths give the
 * same bits:
 *   held inputs       U[d] = f_d X_prev[s_d] + sb[d]        (one (destination, source, factor) per row)
 *   clamp correction  u_c -= S^-1 (y_c - c)                 (S^-1 of the step response, from the master)
 *   implicit residual r = ((ru U + c0 Y0[o0]) + c1 Y1[o1]) - rhs,  U -= Jinv r (column by column)
 * What the kernel does not handle (a Jacobian or step response not yet probed for this step size, a
 * correction that does not converge as a linear unit's does) it hands back to the Python path at a
 * well-defined point (KP_HANDBACK): the step, or the rest of the step from one unit, is then taken by
 * the Python algorithm, which computes the same bits from the same state.
 *
 * C99, libc only; argument checks first; warning-free with -Wall -Wextra -pedantic.
 */
#include <math.h>
#include <stddef.h>
#include <string.h>

#include "fmi2FunctionTypes.h"

#if defined(_WIN32)
#define KP_EXPORT __declspec(dllexport)
#else
#define KP_EXPORT __attribute__((visibility("default")))
#endif

enum { KP_JACOBI = 0, KP_GAUSS_SEIDEL = 1, KP_IMPLICIT = 2 };
enum { KP_DONE = 0, KP_FMU_ERROR = 1, KP_HANDBACK = 2, KP_BAD_PLAN = 3 };
enum { KP_CALL_SET = 0, KP_CALL_STEP = 1, KP_CALL_GET = 2, KP_CALL_GETSTATE = 3, KP_CALL_SETSTATE = 4,
       KP_CALL_SETSRC = 5 };

#define KP_MAX_CONSTRAINED 2

typedef struct {
    fmi2Component comp;
    fmi2SetRealTYPE *set_real;
    fmi2GetRealTYPE *get_real;
    fmi2DoStepTYPE *do_step;
    fmi2GetFMUstateTYPE *get_state;
    fmi2SetFMUstateTYPE *set_state;
    fmi2FMUstate *state;               /* the unit's rollback state, overwritten in place */
    const fmi2ValueReference *vr_u;    /* held inputs: U[u0 .. u0 + n_u) */
    size_t n_u, u0;
    const fmi2ValueReference *vr_y;    /* outputs: Y[y0 .. y0 + n_y) */
    size_t n_y, y0;
    const fmi2ValueReference *vr_s;    /* inputs driven by sources only: the step's source record */
    size_t n_s, s0;
    size_t n_c;                        /* constraints: the first n_c of its U slice and of its Y slice */
    double target[KP_MAX_CONSTRAINED];
    double sinv[KP_MAX_CONSTRAINED * KP_MAX_CONSTRAINED];   /* S^-1, row-major, for the block's step */
    int has_sinv;
    long calls;                        /* FMI calls made by the kernel */
} kp_unit;

typedef struct {
    int algorithm;
    size_t n_units;
    kp_unit *units;            /* in the system's stepping order */
    const size_t *save_order;  /* implicit: the order states are saved and restored in */
    size_t nu, ny, rows;
    double *X;                 /* rows x (nu + ny), row-major: the master's ring */
    const long *w_src;         /* per unknown: index into the previous row [U, Y], or -1 */
    const double *w_fac;
    const unsigned char *bond; /* per unknown: driven by a bond (else a constraint input) */
    const double *ru, *c0, *c1;
    const long *o0, *o1;       /* implicit residual terms (indices into Y) */
    const long *coupled;       /* indices into Y of the coupled outputs */
    size_t n_coupled;
    const double *jinv;        /* nu x nu, row-major (implicit) */
    double tol;
    int max_iter;
    double *work;              /* 3 nu doubles */
    /* results of the last call */
    long corrections, rollbacks;
    int code, fail_status, fail_call;
    long fail_unit, fail_step;
} kp_plan;

/* Python's max(a, b): a unless b > a (NaN never replaces). */
static double pymax(double a, double b) { return b > a ? b : a; }

static double absmax(const double *x, size_t n)
{
    double m = fabs(x[0]);
    size_t i;
    for (i = 1; i < n; i++) m = pymax(m, fabs(x[i]));
    return m;
}

static int fail(kp_plan *p, size_t unit, int call, int status)
{
    p->code = KP_FMU_ERROR;
    p->fail_unit = (long)unit;
    p->fail_call = call;
    p->fail_status = status;
    return -1;
}

/* Set the unit's held inputs (and its source-only inputs), step it, read its outputs. */
static int step_unit(kp_plan *p, size_t j, double t, double h, const double *U, double *Y, const double *src)
{
    kp_unit *u = &p->units[j];
    int st;
    if (u->n_s) {
        st = u->set_real(u->comp, u->vr_s, u->n_s, src + 2 * p->nu + u->s0);
        u->calls++;
        if (st > fmi2Warning) return fail(p, j, KP_CALL_SETSRC, st);
    }
    if (u->n_u) {
        st = u->set_real(u->comp, u->vr_u, u->n_u, U + u->u0);
        u->calls++;
        if (st > fmi2Warning) return fail(p, j, KP_CALL_SET, st);
    }
    st = u->do_step(u->comp, t, h, fmi2True);
    u->calls++;
    if (st > fmi2Warning) return fail(p, j, KP_CALL_STEP, st);
    if (u->n_y) {
        st = u->get_real(u->comp, u->vr_y, u->n_y, Y + u->y0);
        u->calls++;
        if (st > fmi2Warning) return fail(p, j, KP_CALL_GET, st);
    }
    return 0;
}

static int save_state(kp_plan *p, size_t j)
{
    kp_unit *u = &p->units[j];
    int st = u->get_state(u->comp, u->state);
    u->calls++;
    return st > fmi2Warning ? fail(p, j, KP_CALL_GETSTATE, st) : 0;
}

static int restore_state(kp_plan *p, size_t j)
{
    kp_unit *u = &p->units[j];
    int st = u->set_state(u->comp, *u->state);
    u->calls++;
    return st > fmi2Warning ? fail(p, j, KP_CALL_SETSTATE, st) : 0;
}

/* None (0) when the constrained outputs meet their values within tol * max(1, |y_c|, |u_c|), else 1 (miss). */
static int constraint_missed(const kp_plan *p, const kp_unit *u, const double *U, const double *Y, double *miss)
{
    const double *yc = Y + u->y0, *uc = U + u->u0;
    double m, scale, sum = 0.0;
    size_t i;
    for (i = 0; i < u->n_c; i++) miss[i] = yc[i] - u->target[i];
    m = absmax(miss, u->n_c);
    scale = pymax(pymax(1.0, absmax(yc, u->n_c)), absmax(uc, u->n_c));
    for (i = 0; i < u->n_c; i++) sum += miss[i];
    return !(m <= p->tol * scale && isfinite(sum));
}

/* Step a unit with constraints: one correction with S^-1 (two at most), as CouplingAlgorithm._constrained_step.
 * Returns 0 (met), -1 (FMU error), 1 (hand back: the unit is rolled back, its constraint inputs restored). */
static int constrained_step(kp_plan *p, size_t j, double t, double h, double *U, double *Y, const double *src)
{
    kp_unit *u = &p->units[j];
    double miss[KP_MAX_CONSTRAINED], held[KP_MAX_CONSTRAINED];
    int attempt;
    size_t i;
    if (!u->n_c) return step_unit(p, j, t, h, U, Y, src);
    if (save_state(p, j)) return -1;
    for (i = 0; i < u->n_c; i++) held[i] = U[u->u0 + i];
    if (step_unit(p, j, t, h, U, Y, src)) return -1;
    if (!constraint_missed(p, u, U, Y, miss)) return 0;
    for (attempt = 0; attempt < 2; attempt++) {
        double *uc = U + u->u0;
        if (u->n_c == 2) {
            const double *s = u->sinv;
            double m0 = miss[0], m1 = miss[1], u0 = uc[0], u1 = uc[1];
            uc[0] = u0 - (s[0] * m0 + s[1] * m1);
            uc[1] = u1 - (s[2] * m0 + s[3] * m1);
        } else {
            uc[0] = uc[0] - u->sinv[0] * miss[0];
        }
        if (restore_state(p, j)) return -1;
        if (step_unit(p, j, t, h, U, Y, src)) return -1;
        if (!constraint_missed(p, u, U, Y, miss)) {
            p->rollbacks += attempt + 1;
            p->corrections += attempt + 1;
            return 0;
        }
    }
    /* the Python path now probes the step response again: hand the unit back as it was before its step */
    if (restore_state(p, j)) return -1;
    for (i = 0; i < u->n_c; i++) U[u->u0 + i] = held[i];
    return 1;
}

/* Held inputs of unknown d from the previous step vector (Coupling.explicit_inputs_into). */
static double explicit_input(const kp_plan *p, size_t d, const double *Xprev, const double *sb)
{
    long s = p->w_src[d];
    return (s < 0 ? 0.0 : p->w_fac[d] * Xprev[s]) + sb[d];
}

static int implicit_ok(const kp_plan *p, const double *r, const double *U, const double *Y)
{
    double sum = 0.0, scale = 1.0, m;
    size_t i;
    for (i = 0; i < p->nu; i++) sum += r[i];
    if (!isfinite(sum)) return 0;
    if (p->nu) scale = pymax(scale, absmax(U, p->nu));
    if (p->n_coupled) {
        m = fabs(Y[p->coupled[0]]);
        for (i = 1; i < p->n_coupled; i++) m = pymax(m, fabs(Y[p->coupled[i]]));
        scale = pymax(scale, m);
    }
    return absmax(r, p->nu) <= p->tol * scale;
}

static void implicit_residual(const kp_plan *p, const double *U, const double *Y0, const double *Y1,
                              const double *rhs, double *r)
{
    size_t i;
    for (i = 0; i < p->nu; i++)
        r[i] = ((p->ru[i] * U[i] + p->c0[i] * Y0[p->o0[i]]) + p->c1[i] * Y1[p->o1[i]]) - rhs[i];
}

static int step_all(kp_plan *p, double t, double h, const double *U, double *Y, const double *src)
{
    size_t j;
    for (j = 0; j < p->n_units; j++)
        if (step_unit(p, j, t, h, U, Y, src)) return -1;
    return 0;
}

/* One implicit step; 0 done, -1 FMU error, 1 hand back (all units restored to the step's start). */
static int implicit_step(kp_plan *p, double t, double h, const double *Xprev, double *U, double *Y,
                         const double *src)
{
    const size_t nu = p->nu;
    const double *Y0 = Xprev + nu, *rhs = src + nu;
    double *r = p->work, *d = p->work + nu;
    long corr = 0, roll = 0;
    size_t i, j;
    int it;
    for (j = 0; j < p->n_units; j++)
        if (save_state(p, p->save_order[j])) return -1;
    memcpy(U, Xprev, nu * sizeof(double));
    if (step_all(p, t, h, U, Y, src)) return -1;
    implicit_residual(p, U, Y0, Y, rhs, r);
    for (it = 0; it < p->max_iter; it++) {
        if (implicit_ok(p, r, U, Y)) {
            p->corrections += corr;
            p->rollbacks += roll;
            return 0;
        }
        if (it == 2) break;    /* the Python path refreshes the Jacobian here */
        for (i = 0; i < nu; i++) d[i] = p->jinv[i * nu] * r[0];
        for (j = 1; j < nu; j++)
            for (i = 0; i < nu; i++) d[i] = d[i] + p->jinv[i * nu + j] * r[j];
        for (i = 0; i < nu; i++) U[i] = U[i] - d[i];
        for (j = 0; j < p->n_units; j++)
            if (restore_state(p, p->save_order[j])) return -1;
        roll++;
        if (step_all(p, t, h, U, Y, src)) return -1;
        implicit_residual(p, U, Y0, Y, rhs, r);
        corr++;
    }
    for (j = 0; j < p->n_units; j++)
        if (restore_state(p, p->save_order[j])) return -1;
    return 1;
}

/*
 * Take up to n macro steps from row `row` of the ring: step i starts at t[i], has size h, reads the
 * previous row and writes row (row + 1 + i) mod rows; src + i * src_stride is its source record
 * [sources on the bond inputs (nu) | right-hand side of the interface equations (nu) | source-only inputs].
 * Returns the number of complete steps; p->code says why it stopped (KP_DONE: all n; KP_FMU_ERROR:
 * fail_* name the unit, the call and the status; KP_HANDBACK: the step `returned` is to be taken by the
 * Python path, from unit fail_unit in the stepping order on (jacobi, gauss-seidel), or whole (implicit)).
 */
KP_EXPORT long kp_run(kp_plan *p, size_t row, size_t n, const double *t, double h, const double *src,
                      size_t src_stride)
{
    const size_t nx = p ? p->nu + p->ny : 0;
    size_t i, j = 0, d;
    if (!p || !p->X || !p->units || !t || !src || row >= p->rows || p->rows < 2) {
        if (p) p->code = KP_BAD_PLAN;
        return 0;
    }
    p->code = KP_DONE;
    p->fail_unit = p->fail_step = -1;
    for (i = 0; i < n; i++) {
        const double *Xprev = p->X + row * nx;
        const double *rec = src + i * src_stride;
        size_t next = row + 1 == p->rows ? 0 : row + 1;
        double *U = p->X + next * nx, *Y = U + p->nu;
        int rc = 0;
        p->fail_step = (long)i;
        if (p->algorithm == KP_JACOBI) {
            for (d = 0; d < p->nu; d++) U[d] = explicit_input(p, d, Xprev, rec);
            for (j = 0; j < p->n_units && rc == 0; j++) rc = constrained_step(p, j, t[i], h, U, Y, rec);
        } else if (p->algorithm == KP_GAUSS_SEIDEL) {
            memcpy(U, Xprev, nx * sizeof(double));
            for (j = 0; j < p->n_units && rc == 0; j++) {
                const kp_unit *u = &p->units[j];
                for (d = u->u0; d < u->u0 + u->n_u; d++)
                    if (p->bond[d]) U[d] = p->w_fac[d] * Y[p->w_src[d] - (long)p->nu] + rec[d];
                rc = constrained_step(p, j, t[i], h, U, Y, rec);
            }
        } else {
            rc = implicit_step(p, t[i], h, Xprev, U, Y, rec);
        }
        if (rc < 0) return (long)i;
        if (rc > 0) {
            p->code = KP_HANDBACK;
            if (p->algorithm != KP_IMPLICIT) p->fail_unit = (long)(j - 1);
            return (long)i;
        }
        row = next;
    }
    p->fail_step = -1;
    return (long)n;
}

/*
 * The recorder's rows as CSV text in repr's layout, from orjson's "[[a,b],[c,d]]" of a float array
 * (orchestrator.store.csv._format_rows; its Python fix-ups are the reference): rows on lines, and the
 * three places where orjson's shortest round-trip digits are laid out differently from repr's --
 * 1e-5 <= |x| < 1e-4 in fixed notation (0.0000D... -> D....e-05), a one-digit negative exponent
 * (e-7 -> e-07) and a positive exponent without its sign (e16 -> e+16). One pass; `out` holds at least
 * 2 n + 16 bytes. Returns the length written, or (size_t)-1 when `in` is not such a nested array.
 */
/* At the start of a number: orjson's fixed notation of 1e-5 <= |x| < 1e-4, [-]0.0000D..., as repr's D....e-05.
 * Returns the input bytes consumed (0: not that case); the output is written at out + *o. */
static size_t e5_number(const char *in, size_t i, size_t end, char *out, size_t *o)
{
    size_t k = i, j;
    if (k < end && in[k] == '-') k++;
    if (end - k < 7 || in[k] != '0' || in[k + 2] != '0' || memcmp(in + k, "0.0000", 6) != 0 || in[k + 6] < '1' || in[k + 6] > '9') return 0;
    if (k > i) out[(*o)++] = '-';
    out[(*o)++] = in[k + 6];
    for (j = k + 7; j < end && in[j] != ',' && in[j] != ']'; j++) ;
    if (j > k + 7) {
        out[(*o)++] = '.';
        memcpy(out + *o, in + k + 7, j - k - 7);
        *o += j - k - 7;
    }
    memcpy(out + *o, "e-05", 4);
    *o += 4;
    return j - i;
}

#define KP_ONES 0x0101010101010101ULL
#define KP_HIGH 0x8080808080808080ULL

/* Flags (the high bit of each byte) of the bytes of w equal to c; the lowest flag is the first such byte. */
static unsigned long long bytes_equal(unsigned long long w, unsigned char c)
{
    unsigned long long t = w ^ (KP_ONES * c);
    return (t - KP_ONES) & ~t & KP_HIGH;
}

/* The byte index of the lowest flag of m (m != 0). */
static size_t first_flag(unsigned long long m)
{
#if defined(__GNUC__) || defined(__clang__)
    return (size_t)__builtin_ctzll(m) >> 3;
#else
    size_t k = 0;
    while (!(m & 0x80ULL)) {
        m >>= 8;
        k++;
    }
    return k;
#endif
}

static int little_endian(void)
{
    const unsigned int one = 1;
    unsigned char first;
    memcpy(&first, &one, 1);
    return first == 1;
}

KP_EXPORT size_t kp_json_rows_to_csv(const char *in, size_t n, char *out)
{
    size_t i = 2, end, o = 0;
    const int swar = little_endian();
    if (!in || !out || n < 4 || in[0] != '[' || in[1] != '[' || in[n - 1] != ']' || in[n - 2] != ']')
        return (size_t)-1;
    end = n - 2;
    i += e5_number(in, i, end, out, &o);
    while (i < end) {
        char c;
        /* copy up to the next ',', 'e' or ']' eight bytes at a time (the bytes after it are rewritten) */
        while (swar && i + 8 <= end) {
            unsigned long long w, m;
            memcpy(&w, in + i, 8);
            memcpy(out + o, &w, 8);
            m = bytes_equal(w, ',') | bytes_equal(w, 'e') | bytes_equal(w, ']');
            if (m) {
                size_t skip = first_flag(m);
                i += skip;
                o += skip;
                break;
            }
            i += 8;
            o += 8;
        }
        if (i >= end) break;
        c = in[i];
        if (c == ',') {
            out[o++] = ',';
            i++;
            i += e5_number(in, i, end, out, &o);
        } else if (c == 'e') {
            out[o++] = 'e';
            i++;
            if (i < end && in[i] == '-') {
                out[o++] = '-';
                i++;
                if (i + 1 <= end && (i + 1 == end || in[i + 1] == ',' || in[i + 1] == ']')) out[o++] = '0';
            } else if (i < end && in[i] >= '0' && in[i] <= '9') {
                out[o++] = '+';
            }
        } else if (c == ']') {                  /* "],[": the next row */
            if (i + 2 >= end || in[i + 1] != ',' || in[i + 2] != '[') return (size_t)-1;
            out[o++] = '\n';
            i += 3;
            i += e5_number(in, i, end, out, &o);
        } else {
            out[o++] = c;
            i++;
        }
    }
    out[o++] = '\n';
    return o;
}

/* The size of the plan structure, so that the loader can check its layout. */
KP_EXPORT size_t kp_plan_size(void) { return sizeof(kp_plan); }
KP_EXPORT size_t kp_unit_size(void) { return sizeof(kp_unit); }

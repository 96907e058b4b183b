/*
 * FMI 2.0 co-simulation runtime for one linear port-Hamiltonian unit.
 *
 * One step over h with the inputs u held is the implicit midpoint rule written for
 * the unknown s (see ph_unit.h):
 *
 *     (M0 + h M1) s1 - h G lam = (M0 - h M1) s0 + h B u,    Gc s1 = 0,
 *
 * solved for the midpoint sm = (s0 + s1)/2, which needs no product with M(h):
 *
 *     (M0 + h M1) sm - (h/2) G lam = M0 s0 + (h/2) B u,   Gc sm = Gc s0 / 2,   s1 = 2 sm - s0,
 *
 * with a factorisation of M(h) = M0 + h M1 cached per step size: a banded
 * LU without pivoting when M(h) has a positive definite symmetric part (Q
 * diagonal: M = Q^-1 + (h/2)(R - J)), a dense LU with partial pivoting otherwise,
 * and a Schur complement of size k for the constraint.  The energy accounts follow
 * the discrete energy identity of the midpoint rule,
 *
 *     H(s1) - H(s0) = h ym^T u - h sm^T D sm,   sm = (s0 + s1)/2,  ym = Yo sm,
 *
 * exactly as in the Python stepper (fmus/ph.py, MidpointStepper).  All unit data
 * (matrices, variables, start values) is in the generated unit_data.c.
 *
 * The FMI layer follows the Modelica Reference-FMUs: a call-sequence mask per
 * function, argument checks first, every function implemented or returning
 * fmi2Error with a logged reason.  Errors are logged whether or not debug
 * logging is on, and a refused call leaves the state untouched.  The whole
 * model state is one plain block, so getting, setting and serialising the FMU
 * state is a copy of it, checked for size, layout, unit kind and build (GUID),
 * and field by field before it is accepted (a valid phase, finite values).
 *
 * A registry of the live instances (a pointer list under a spin lock) is
 * consulted first by every function that takes an fmi2Component: a call on a
 * freed or unknown instance returns fmi2Error without touching memory (there is
 * no logger to report to), and fmi2FreeInstance of such a pointer does nothing,
 * so a double free is harmless.  FMI 2.0 leaves these calls undefined; hosts
 * that make them by mistake survive.  (A pointer freed and then handed out
 * again by malloc for a new instance is that new instance.)
 *
 * C99, libc and libm only.  SPDX-License-Identifier: MIT
 */
#include <math.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "fmi2Functions.h"
#include "ph_unit.h"

/* ------------------------------------------------------------------ phases */
typedef enum {
    phInstantiated = 1 << 0,
    phInitializationMode = 1 << 1,
    phStepComplete = 1 << 2,
    phTerminated = 1 << 3
} phPhase;

#define ANY_PHASE (phInstantiated | phInitializationMode | phStepComplete | phTerminated)
#define MASK_fmi2SetupExperiment phInstantiated
#define MASK_fmi2EnterInitializationMode phInstantiated
#define MASK_fmi2ExitInitializationMode phInitializationMode
#define MASK_fmi2Terminate (phInitializationMode | phStepComplete)
#define MASK_fmi2Reset ANY_PHASE
#define MASK_fmi2GetReal ANY_PHASE
#define MASK_fmi2GetInteger ANY_PHASE
#define MASK_fmi2GetBoolean ANY_PHASE
#define MASK_fmi2GetString ANY_PHASE
#define MASK_fmi2SetReal (phInstantiated | phInitializationMode | phStepComplete)
#define MASK_fmi2SetInteger (phInstantiated | phInitializationMode)
#define MASK_fmi2SetBoolean (phInstantiated | phInitializationMode)
#define MASK_fmi2SetString (phInstantiated | phInitializationMode)
#define MASK_fmi2GetFMUstate ANY_PHASE
#define MASK_fmi2SetFMUstate ANY_PHASE
#define MASK_fmi2DoStep phStepComplete
#define MASK_fmi2GetStatus phStepComplete

#define PH_STATE_MAGIC 0x50485531u /* "PHU1" */
#define PH_STATE_LAYOUT 2u
#define PH_CACHE 8
#define PH_TIME_TOL 1e-9          /* relative tolerance of "the step starts at the current time" */
#define PH_MSG 512

/* The whole model state: one block without pointers (copied, serialised as is). */
typedef struct {
    unsigned int magic;
    unsigned int layout;
    unsigned long size;            /* bytes of the whole block */
    char guid[48];
    char kind[32];
    int phase;
    int nvalues;
    double time;
    double E_in, E_diss, H, E_ext;
    double values[];               /* s[n], lam[k], u[m], p[nic], g[m], v[nlin + 4] */
} phState;

typedef struct {
    double h;
    unsigned long stamp;           /* 0: unused */
    double *lu;                    /* band n x (2 K + 1) (twisted, see band_lu) or dense n x n, row-major */
    double *Mb;                    /* M0 + h M1 in band storage (kl, ku; dense: n - 1, n - 1) */
    int *ipiv;                     /* dense pivots */
    double *Z;                     /* M^-1 G, n x k (column j at Z + j n) */
    double *S;                     /* LU of Gc M^-1 G, k x k */
    int *spiv;
} phFactor;

typedef struct {
    const phUnitData *d;
    fmi2CallbackLogger logger;
    fmi2ComponentEnvironment env;
    char *name;
    int logging;
    int nv;
    size_t state_size;
    phState *st;
    double *work;                  /* scratch: 7 n + 5 k, then n entries kept zero between steps (B u) */
    phFactor cache[PH_CACHE];
    unsigned long clock;
    const double *m0diag, *pdiag;  /* M0 and P when diagonal (e form), else NULL */
    int bandK, bandp, bandw;       /* layout of the band factorisation (see phBand) */
    double *m1band;                /* M1 as a band of half-width bandK (refinement residual), or NULL */
} phInstance;

/* state block views */
#define S_OF(st, d) ((st)->values)
#define LAM_OF(st, d) ((st)->values + (d)->n)
#define U_OF(st, d) ((st)->values + (d)->n + (d)->k)
#define P_OF(st, d) ((st)->values + (d)->n + (d)->k + (d)->m)
#define G_OF(st, d) ((st)->values + (d)->n + (d)->k + (d)->m + (d)->nic)
#define V_OF(st, d) ((st)->values + (d)->n + (d)->k + 2 * (d)->m + (d)->nic)

static const char *const STATUS_CATEGORY[] = {"logStatusOK", "logStatusWarning", "logStatusDiscard",
                                              "logStatusError", "logStatusFatal", "logStatusPending"};

/* ------------------------------------------------------- live instances */
static phInstance **live_list = NULL;
static size_t live_count = 0, live_capacity = 0;
#if defined(__GNUC__) || defined(__clang__)
static volatile int live_guard = 0;
static void live_lock(void) {
    while (__sync_lock_test_and_set(&live_guard, 1)) {
    }
}
static void live_unlock(void) { __sync_lock_release(&live_guard); }
#else
static void live_lock(void) {}
static void live_unlock(void) {}
#endif

/* 1 if c is an instance made by fmi2Instantiate and not freed (compares pointers only, never dereferences c) */
static int live(const void *c) {
    size_t i;
    int found = 0;
    if (c == NULL) return 0;
    live_lock();
    for (i = 0; i < live_count; i++) {
        if (live_list[i] == c) {
            found = 1;
            break;
        }
    }
    live_unlock();
    return found;
}

static int live_add(phInstance *inst) {
    int ok = 1;
    live_lock();
    if (live_count == live_capacity) {
        const size_t cap = live_capacity ? 2 * live_capacity : 16;
        phInstance **grown = (phInstance **)realloc(live_list, cap * sizeof *grown);
        if (grown == NULL) {
            ok = 0;
        } else {
            live_list = grown;
            live_capacity = cap;
        }
    }
    if (ok) live_list[live_count++] = inst;
    live_unlock();
    return ok;
}

/* remove c from the registry; 1 if it was there (the caller then frees it) */
static int live_remove(const void *c) {
    size_t i;
    int found = 0;
    live_lock();
    for (i = 0; i < live_count; i++) {
        if (live_list[i] == c) {
            live_list[i] = live_list[--live_count];
            found = 1;
            break;
        }
    }
    if (live_count == 0) {   /* nothing live: give the list back (no allocation outlives the instances) */
        free(live_list);
        live_list = NULL;
        live_capacity = 0;
    }
    live_unlock();
    return found;
}

/* ----------------------------------------------------------------- logging */
static void vlogMessage(const phInstance *inst, fmi2Status status, const char *fmt, va_list ap) {
    char msg[PH_MSG], esc[2 * PH_MSG];
    size_t i, j;
    if (inst == NULL || inst->logger == NULL) return;
    if (status < fmi2Warning && !inst->logging) return;
    vsnprintf(msg, sizeof msg, fmt, ap);
    /* the message is passed as the format string: escape '%' so both formatting and plain loggers show it */
    for (i = 0, j = 0; msg[i] != '\0' && j + 2 < sizeof esc; i++) {
        esc[j++] = msg[i];
        if (msg[i] == '%') esc[j++] = '%';
    }
    esc[j] = '\0';
    inst->logger(inst->env, inst->name, status,
                 STATUS_CATEGORY[status <= fmi2Pending ? status : fmi2Error], esc);
}

/* log through a live instance (a freed or unknown one has no logger to report to) */
static void logMessage(const phInstance *inst, fmi2Status status, const char *fmt, ...) {
    va_list ap;
    if (!live(inst)) return;
    va_start(ap, fmt);
    vlogMessage(inst, status, fmt, ap);
    va_end(ap);
}

/* log through the instance being built in fmi2Instantiate (not registered yet) */
static void logNew(const phInstance *inst, fmi2Status status, const char *fmt, ...) {
    va_list ap;
    va_start(ap, fmt);
    vlogMessage(inst, status, fmt, ap);
    va_end(ap);
}

static int allowed(phInstance *inst, const char *f, int mask) {
    if (!live(inst)) return 0;
    if (inst->st->phase & mask) return 1;
    logMessage(inst, fmi2Error, "%s: Illegal call sequence (not allowed in the current state of the instance).", f);
    return 0;
}

#define ASSERT_STATE(F)                                                   \
    if (!allowed((phInstance *)c, "fmi2" #F, MASK_fmi2##F)) return fmi2Error

#define CHECK_NOT_NULL(F, p)                                                           \
    if ((p) == NULL) {                                                                 \
        logMessage((phInstance *)c, fmi2Error, "fmi2" #F ": argument " #p " must not be NULL."); \
        return fmi2Error;                                                              \
    }

/* ----------------------------------------------------------- linear algebra */
/* y[row] += alpha val x[col] in storage order; a run of entries of one row is summed in a register
 * (the same additions in the same order: no store-to-load round trip per entry) */
static void coo_apply(const phCoo *A, const double *x, double *y, double alpha) {
    int t = 0;
    while (t < A->nnz) {
        const int r = A->row[t];
        double acc = y[r];
        do {
            acc += alpha * (A->val[t] * x[A->col[t]]);
            t++;
        } while (t < A->nnz && A->row[t] == r);
        y[r] = acc;
    }
}

static double coo_quad(const phCoo *A, const double *x) {
    int t;
    double q = 0.0;
    for (t = 0; t < A->nnz; t++) q += x[A->row[t]] * (A->val[t] * x[A->col[t]]);
    return q;
}

/* the values of A if A is diagonal (n entries, entry t at (t, t)), else NULL: a faster path, same sums */
static const double *diagonal_of(const phCoo *A, int n) {
    int t;
    if (A->nnz != n) return NULL;
    for (t = 0; t < n; t++)
        if (A->row[t] != t || A->col[t] != t) return NULL;
    return A->val;
}

static double energy_of(const phUnitData *d, const double *pdiag, const double *s) {
    int i;
    double q = 0.0;
    if (pdiag == NULL) return 0.5 * coo_quad(&d->P, s);
    for (i = 0; i < d->n; i++) q += s[i] * (pdiag[i] * s[i]);
    return 0.5 * q;
}

static void factor_release(phFactor *f) {
    free(f->lu);
    free(f->Mb);
    free(f->ipiv);
    free(f->Z);
    free(f->S);
    free(f->spiv);
    memset(f, 0, sizeof *f);
}

/* LU with partial pivoting of a dense k x k (or n x n) row-major matrix; 0 on success */
static int dense_lu(double *a, int *piv, int n) {
    int i, j, p, r;
    for (p = 0; p < n; p++) {
        double best = fabs(a[p * n + p]);
        r = p;
        for (i = p + 1; i < n; i++)
            if (fabs(a[i * n + p]) > best) { best = fabs(a[i * n + p]); r = i; }
        piv[p] = r;
        if (!(best > 0.0) || !isfinite(best)) return -1;
        if (r != p)
            for (j = 0; j < n; j++) { double t = a[p * n + j]; a[p * n + j] = a[r * n + j]; a[r * n + j] = t; }
        for (i = p + 1; i < n; i++) {
            double l = a[i * n + p] / a[p * n + p];
            a[i * n + p] = l;
            for (j = p + 1; j < n; j++) a[i * n + j] -= l * a[p * n + j];
        }
    }
    return 0;
}

static void dense_solve(const double *a, const int *piv, int n, double *b) {
    int i, j;
    for (i = 0; i < n; i++)
        if (piv[i] != i) { double t = b[i]; b[i] = b[piv[i]]; b[piv[i]] = t; }
    for (i = 0; i < n; i++)
        for (j = 0; j < i; j++) b[i] -= a[i * n + j] * b[j];
    for (i = n - 1; i >= 0; i--) {
        for (j = i + 1; j < n; j++) b[i] -= a[i * n + j] * b[j];
        b[i] /= a[i * n + i];
    }
}

/* ------------------------------------------------- twisted band factorisation
 * M(h) (band kl, ku; stored as a symmetric band of half-width K = max(kl, ku), row-major,
 * a[i W + (j - i + K)] = M(i, j), W = 2 K + 1, zero outside the matrix) is factorised by Gaussian
 * elimination without pivoting in the order
 *
 *     top rows 0, 1, ..., p - 1 downwards, bottom rows n - 1, n - 2, ..., p + w upwards,
 *     then the interface rows p, ..., p + w - 1,
 *
 * with w = K: the top and bottom blocks are not coupled to each other, only to the interface, so
 * every fill-in stays inside the band (a "twisted" or burn-at-both-ends factorisation; for a
 * symmetric reordering of M the symmetric part stays positive definite, so no pivoting is needed).
 * Each triangular sweep is then two independent recurrences (top and bottom) run side by side plus
 * w interface rows: half the latency of one sweep over n rows, and no extra operation.  Entries
 * eliminated before their row's pivot hold the multipliers (L, unit diagonal); the others hold
 * U1 = D^-1 U, each entry divided by the pivot of its row, with the pivots D on the diagonal.  The backward
 * sweep divides y[i] by its pivot before the recurrence needs it (off the critical path): a product with a
 * rounded reciprocal would give all entries of a row the same relative error, a fixed perturbation of M
 * whose symmetric part shows as a drift of the energy balance (measured: about 2x the drift at N = 1000).
 * p = n, w = 0 is the plain LU. */
typedef struct {
    int n, K, p, w;
} phBand;

/* position of row i in the elimination order */
static int tw_rank(const phBand *b, int i) {
    if (i < b->p) return i;
    if (i >= b->p + b->w) return b->p + (b->n - 1 - i);
    return b->n - b->w + (i - b->p);
}

/* row eliminated at position s */
static int tw_row(const phBand *b, int s) {
    if (s < b->p) return s;
    if (s < b->n - b->w) return b->n - 1 - (s - b->p);
    return b->p + (s - (b->n - b->w));
}

static phBand tw_layout(int n, int K) {
    phBand b;
    b.n = n;
    /* a diagonal M (K = 0, e.g. the static feedback's lag: J = 0, R and Q diagonal) is stored as a band of
     * half-width 1 with zeros beside the diagonal: the sweeps are compiled for K = 1..4 only */
    b.K = K < 1 ? 1 : K;
    K = b.K;
    if (K >= 1 && K <= 4 && n >= 4 * K + 8) {   /* two recurrences of at least K + 4 rows each */
        b.w = K;
        b.p = (n - K) / 2;
    } else {                                   /* plain LU: small or wide matrices */
        b.w = 0;
        b.p = n;
    }
    return b;
}

/* 0 on success, -1 on a zero or non-finite pivot */
static int band_lu(const phBand *b, double *a) {
    const int n = b->n, K = b->K, W = 2 * K + 1;
    int s, r, c;
    for (s = 0; s < n; s++) {
        const int q = tw_row(b, s);
        const int lo = q - K > 0 ? q - K : 0, hi = q + K < n - 1 ? q + K : n - 1;
        const double *aq = a + q * W + K - q;   /* aq[j] = A(q, j) */
        const double piv = aq[q];
        if (!(fabs(piv) > 0.0) || !isfinite(piv)) return -1;
        for (r = lo; r <= hi; r++) {
            double *ar = a + r * W + K - r;
            double l;
            if (r == q || tw_rank(b, r) < s) continue;
            l = ar[q] / piv;
            ar[q] = l;
            for (c = lo; c <= hi; c++)
                if (c != q && tw_rank(b, c) > s) {
                    if (c - r > K || r - c > K) return -1;   /* cannot happen for w >= K; never write outside */
                    ar[c] -= l * aq[c];
                }
        }
    }
    for (r = 0; r < n; r++) {   /* U = D U1 with a unit upper factor U1, D the diagonal of the band */
        double *ar = a + r * W + K - r;
        const int lo = r - K > 0 ? r - K : 0, hi = r + K < n - 1 ? r + K : n - 1, s0 = tw_rank(b, r);
        for (c = lo; c <= hi; c++)
            if (c != r && tw_rank(b, c) > s0) ar[c] /= ar[r];
    }
    return 0;
}

/* The right-hand side of row i of the forward sweep: b[i], or for the step (m0 != NULL)
 * m0[i] s0[i] + hh r[i], with a copy of s0[i] kept in bk[i] and of the right-hand side in rh[i] (if rh). */
#define TW_RHS(i) (fused ? tw_rhs(m0, s0, r, hh, bk, rh, i) : b[i])

static double tw_rhs(const double *m0, const double *s0, const double *r, double hh, double *bk, double *rh, int i) {
    const double v = m0[i] * s0[i] + hh * r[i];
    bk[i] = s0[i];
    if (rh) rh[i] = v;
    return v;
}

/* The forward sweep L y = rhs (into y; y may be b) for K <= 4: each recurrence keeps its last K unknowns
 * in registers (older terms first, the newest one last: one multiply-add per row on the critical path) */
static inline void tw_forward_k(const phBand *bd, const double *a, const double *b, const double *m0,
                                const double *s0, const double *r, double hh, double *bk, double *rh, double *y,
                                const int K, const int fused) {
    const int n = bd->n, W = 2 * K + 1, p = bd->p, w = bd->w, nb = n - p - w;
    int i, j, c;
    double t1 = 0.0, t2 = 0.0, t3 = 0.0, t4 = 0.0;   /* y[i-1] .. y[i-4] of the top recurrence */
    double u1 = 0.0, u2 = 0.0, u3 = 0.0, u4 = 0.0;   /* y[i+1] .. y[i+4] of the bottom one */
#define TW_TOP(j)                                                                  \
    {                                                                              \
        const double *ai = a + (j) * W + K;   /* ai[-q] = L(j, j - q), zero outside the matrix */ \
        double t = TW_RHS(j);                                                      \
        if (K >= 4) t -= ai[-4] * t4;                                              \
        if (K >= 3) t -= ai[-3] * t3;                                              \
        if (K >= 2) t -= ai[-2] * t2;                                              \
        t -= ai[-1] * t1;                                                          \
        y[j] = t;                                                                  \
        t4 = t3; t3 = t2; t2 = t1; t1 = t;                                         \
    }
#define TW_BOTTOM(j)                                                               \
    {                                                                              \
        const int ib = n - 1 - (j);                                                \
        const double *ai = a + ib * W + K;    /* ai[q] = L(ib, ib + q) */          \
        double t = TW_RHS(ib);                                                     \
        if (K >= 4) t -= ai[4] * u4;                                               \
        if (K >= 3) t -= ai[3] * u3;                                               \
        if (K >= 2) t -= ai[2] * u2;                                               \
        t -= ai[1] * u1;                                                           \
        y[ib] = t;                                                                 \
        u4 = u3; u3 = u2; u2 = u1; u1 = t;                                         \
    }
    for (j = 0; j < p && j < nb; j++) {   /* the two recurrences side by side */
        TW_TOP(j)
        TW_BOTTOM(j)
    }
    for (; j < p; j++) TW_TOP(j)
    for (; j < nb; j++) TW_BOTTOM(j)
#undef TW_TOP
#undef TW_BOTTOM
    for (i = p; i < p + w; i++) {   /* interface: every neighbour in the bottom, the top or before it */
        const double *ai = a + i * W + K - i;
        double t = TW_RHS(i);
        for (c = i + K < n - 1 ? i + K : n - 1; c >= p + w; c--) t -= ai[c] * y[c];
        for (c = i - K; c < i; c++) t -= ai[c] * y[c];   /* the newest unknown last */
        y[i] = t;
    }
}
#undef TW_RHS

/* The backward sweep U1 x = D^-1 y in place (y = x; D the diagonal of the band).  For the step (s0 != NULL, no constraint): the
 * midpoint is sm = x, or sm = base + x (refinement: base += x); the new state s1 = 2 sm - s0 overwrites s0
 * and its energy sum_i s1[i] (pd[i] s1[i]) is returned (one partial sum per recurrence). */
#define TW_NEW_STATE(i, t, acc)                                              \
    if (fused) {                                                             \
        const double v = base ? base[i] + (t) : (t), s1 = 2.0 * v - s0[i];   \
        if (base) base[i] = v;                                               \
        s0[i] = s1;                                                          \
        acc += s1 * (pd[i] * s1);                                            \
    }

static inline double tw_backward_k(const phBand *bd, const double *a, double *x, double *base,
                                   double *s0, const double *pd, const int K, const int fused) {
    const int n = bd->n, W = 2 * K + 1, p = bd->p, w = bd->w, nb = n - p - w;
    int i, j, c;
    double t1, t2, t3, t4, u1, u2, u3, u4, ht = 0.0, hb = 0.0, hi = 0.0;
    for (i = p + w - 1; i >= p; i--) {   /* interface first: its later rows only */
        const double *ai = a + i * W + K - i;
        double t = x[i] / ai[i];
        for (c = p + w - 1; c > i; c--) t -= ai[c] * x[c];
        x[i] = t;
        TW_NEW_STATE(i, t, hi)
    }
    /* windows: x[i+1] .. x[i+4] of the top recurrence, x[i-1] .. x[i-4] of the bottom one (interface or 0) */
    t1 = p < n ? x[p] : 0.0;
    t2 = p + 1 < n && w > 1 ? x[p + 1] : 0.0;
    t3 = p + 2 < n && w > 2 ? x[p + 2] : 0.0;
    t4 = p + 3 < n && w > 3 ? x[p + 3] : 0.0;
    u1 = w > 0 ? x[p + w - 1] : 0.0;
    u2 = w > 1 ? x[p + w - 2] : 0.0;
    u3 = w > 2 ? x[p + w - 3] : 0.0;
    u4 = w > 3 ? x[p + w - 4] : 0.0;
#define TW_TOP(j)                                                                  \
    {                                                                              \
        const int it = p - 1 - (j);                                                \
        const double *ai = a + it * W + K;    /* ai[q] = U1(it, it + q) */         \
        double t = x[it] / ai[0];                                                  \
        if (K >= 4) t -= ai[4] * t4;                                               \
        if (K >= 3) t -= ai[3] * t3;                                               \
        if (K >= 2) t -= ai[2] * t2;                                               \
        t -= ai[1] * t1;                                                           \
        x[it] = t;                                                                 \
        t4 = t3; t3 = t2; t2 = t1; t1 = t;                                         \
        TW_NEW_STATE(it, t, ht)                                                    \
    }
#define TW_BOTTOM(j)                                                               \
    {                                                                              \
        const int ib = p + w + (j);                                                \
        const double *ai = a + ib * W + K;    /* ai[-q] = U1(ib, ib - q) */        \
        double t = x[ib] / ai[0];                                                  \
        if (K >= 4) t -= ai[-4] * u4;                                              \
        if (K >= 3) t -= ai[-3] * u3;                                              \
        if (K >= 2) t -= ai[-2] * u2;                                              \
        t -= ai[-1] * u1;                                                          \
        x[ib] = t;                                                                 \
        u4 = u3; u3 = u2; u2 = u1; u1 = t;                                         \
        TW_NEW_STATE(ib, t, hb)                                                    \
    }
    for (j = 0; j < p && j < nb; j++) {   /* the two recurrences side by side */
        TW_TOP(j)
        TW_BOTTOM(j)
    }
    for (; j < p; j++) TW_TOP(j)
    for (; j < nb; j++) TW_BOTTOM(j)
#undef TW_TOP
#undef TW_BOTTOM
    return (ht + hb) + hi;
}
#undef TW_NEW_STATE

/* the sweeps compiled for each half-width K <= 4 and for the plain or the fused use (constants in each) */
static void tw_forward(const phBand *bd, const double *a, const double *b, const double *m0, const double *s0,
                       const double *r, double hh, double *bk, double *rh, double *y) {
    const int f = m0 != NULL;
    switch (bd->K + 4 * f) {
    case 1: tw_forward_k(bd, a, b, m0, s0, r, hh, bk, rh, y, 1, 0); break;
    case 2: tw_forward_k(bd, a, b, m0, s0, r, hh, bk, rh, y, 2, 0); break;
    case 3: tw_forward_k(bd, a, b, m0, s0, r, hh, bk, rh, y, 3, 0); break;
    case 4: tw_forward_k(bd, a, b, m0, s0, r, hh, bk, rh, y, 4, 0); break;
    case 5: tw_forward_k(bd, a, b, m0, s0, r, hh, bk, rh, y, 1, 1); break;
    case 6: tw_forward_k(bd, a, b, m0, s0, r, hh, bk, rh, y, 2, 1); break;
    case 7: tw_forward_k(bd, a, b, m0, s0, r, hh, bk, rh, y, 3, 1); break;
    default: tw_forward_k(bd, a, b, m0, s0, r, hh, bk, rh, y, 4, 1); break;
    }
}

static double tw_backward(const phBand *bd, const double *a, double *x, double *base,
                          double *s0, const double *pd) {
    const int f = s0 != NULL;
    switch (bd->K + 4 * f) {
    case 1: return tw_backward_k(bd, a, x, base, s0, pd, 1, 0);
    case 2: return tw_backward_k(bd, a, x, base, s0, pd, 2, 0);
    case 3: return tw_backward_k(bd, a, x, base, s0, pd, 3, 0);
    case 4: return tw_backward_k(bd, a, x, base, s0, pd, 4, 0);
    case 5: return tw_backward_k(bd, a, x, base, s0, pd, 1, 1);
    case 6: return tw_backward_k(bd, a, x, base, s0, pd, 2, 1);
    case 7: return tw_backward_k(bd, a, x, base, s0, pd, 3, 1);
    default: return tw_backward_k(bd, a, x, base, s0, pd, 4, 1);
    }
}

/* generic sweeps (K > 4: plain LU order) */
static void band_solve_wide(const phBand *bd, const double *a, double *b) {
    const int n = bd->n, K = bd->K, W = 2 * K + 1;
    int i, j;
    for (i = 0; i < n; i++) {
        const double *ai = a + i * W + K - i;
        const int j0 = i - K > 0 ? i - K : 0;
        double t = b[i];
        for (j = j0; j < i; j++) t -= ai[j] * b[j];
        b[i] = t;
    }
    for (i = n - 1; i >= 0; i--) {   /* the newest unknown last: one multiply-add on the critical path */
        const double *ai = a + i * W + K - i;
        const int j1 = i + K < n - 1 ? i + K : n - 1;
        double t = b[i] / ai[i];
        for (j = j1; j > i; j--) t -= ai[j] * b[j];
        b[i] = t;
    }
}

static void band_solve(const phBand *bd, const double *a, double *b) {
    if (bd->K > 4) {
        band_solve_wide(bd, a, b);
        return;
    }
    tw_forward(bd, a, b, NULL, NULL, NULL, 0.0, NULL, NULL, b);
    (void)tw_backward(bd, a, b, NULL, NULL, NULL);
}

/* y = A x for A in band storage (kl, ku) */
static void band_apply(const double *a, int n, int kl, int ku, const double *x, double *y) {
    const int w = kl + ku + 1;
    int i, j;
    for (i = 0; i < n; i++) {
        double t = 0.0;
        if (i >= kl && i + ku < n) {   /* interior row: a fixed-length dot product */
            const double *ai = a + i * w, *xi = x + i - kl;
            for (j = 0; j < w; j++) t += ai[j] * xi[j];
        } else {
            const double *ai = a + i * w + kl - i;
            const int j0 = i - kl > 0 ? i - kl : 0, j1 = i + ku < n - 1 ? i + ku : n - 1;
            for (j = j0; j <= j1; j++) t += ai[j] * x[j];
        }
        y[i] = t;
    }
}

static phBand band_of(const phInstance *inst) {
    phBand b;
    b.n = inst->d->n;
    b.K = inst->bandK;
    b.p = inst->bandp;
    b.w = inst->bandw;
    return b;
}

static void m_solve(const phInstance *inst, const phFactor *f, double *b) {
    const phBand bd = band_of(inst);
    if (inst->d->pivot) dense_solve(f->lu, f->ipiv, inst->d->n, b);
    else band_solve(&bd, f->lu, b);
}

/* band widths of the stored M(h), N(h) */
static int band_kl(const phUnitData *d) { return d->pivot ? d->n - 1 : d->kl; }
static int band_ku(const phUnitData *d) { return d->pivot ? d->n - 1 : d->ku; }

/* Factorise M(h) (and the Schur complement of the constraint); NULL with a logged reason on failure */
static phFactor *factor(phInstance *inst, double h) {
    const phUnitData *d = inst->d;
    const int n = d->n, k = d->k, w = d->pivot ? n : 2 * inst->bandK + 1;
    const phBand bd = band_of(inst);
    phFactor *f = NULL;
    int t, i, j;
    for (i = 0; i < PH_CACHE; i++)
        if (inst->cache[i].stamp && inst->cache[i].h == h) {
            inst->cache[i].stamp = ++inst->clock;
            return &inst->cache[i];
        }
    for (i = 0; i < PH_CACHE; i++)   /* a free slot, else the least recently used one */
        if (f == NULL || inst->cache[i].stamp < f->stamp) f = &inst->cache[i];
    factor_release(f);
    f->lu = (double *)calloc((size_t)n * (size_t)w, sizeof(double));
    f->Mb = (double *)calloc((size_t)n * (size_t)(band_kl(d) + band_ku(d) + 1), sizeof(double));
    f->ipiv = (int *)calloc((size_t)n, sizeof(int));
    f->Z = (double *)calloc((size_t)n * (size_t)(k > 0 ? k : 1), sizeof(double));
    f->S = (double *)calloc((size_t)(k > 0 ? k * k : 1), sizeof(double));
    f->spiv = (int *)calloc((size_t)(k > 0 ? k : 1), sizeof(int));
    if (!f->lu || !f->Mb || !f->ipiv || !f->Z || !f->S || !f->spiv) {
        factor_release(f);
        logMessage(inst, fmi2Error, "fmi2DoStep: out of memory for the step matrix (%d unknowns).", n);
        return NULL;
    }
    for (t = 0; t < 2; t++) {   /* M(h) = M0 + h M1, entry by entry */
        const phCoo *A = t == 0 ? &d->M0 : &d->M1;
        const int bkl = band_kl(d), bw = band_kl(d) + band_ku(d) + 1;
        int q;
        for (q = 0; q < A->nnz; q++) {
            const int r = A->row[q], col = A->col[q];
            if (col - r > band_ku(d) || r - col > bkl) {
                factor_release(f);
                logMessage(inst, fmi2Error, "fmi2DoStep: unit data inconsistent: entry (%d, %d) outside the band.", r, col);
                return NULL;
            }
            f->Mb[r * bw + (col - r + bkl)] += t == 0 ? A->val[q] : h * A->val[q];
        }
    }
    {   /* the matrix to factorise, from the band copy of M(h) */
        const int bkl = band_kl(d), bw = band_kl(d) + band_ku(d) + 1;
        int r, col;
        for (r = 0; r < n; r++)
            for (col = r - bkl > 0 ? r - bkl : 0; col <= (r + band_ku(d) < n - 1 ? r + band_ku(d) : n - 1); col++) {
                const double v = f->Mb[r * bw + (col - r + bkl)];
                if (d->pivot) f->lu[r * n + col] = v;
                else f->lu[r * w + (col - r + inst->bandK)] = v;
            }
    }
    if ((d->pivot ? dense_lu(f->lu, f->ipiv, n) : band_lu(&bd, f->lu)) != 0) {
        factor_release(f);
        logMessage(inst, fmi2Error, "fmi2DoStep: the step matrix for h = %.17g is singular or not finite.", h);
        return NULL;
    }
    if (k > 0) {
        double *col = inst->work;
        for (j = 0; j < k; j++) {   /* Z(:, j) = M^-1 G(:, j) */
            double *z = f->Z + (size_t)j * (size_t)n;
            for (t = 0; t < d->G.nnz; t++)
                if (d->G.col[t] == j) z[d->G.row[t]] += d->G.val[t];
            m_solve(inst, f, z);
        }
        for (j = 0; j < k; j++) {   /* S(:, j) = Gc Z(:, j) */
            memset(col, 0, sizeof(double) * (size_t)k);
            coo_apply(&d->Gc, f->Z + (size_t)j * (size_t)n, col, 1.0);
            for (i = 0; i < k; i++) f->S[i * k + j] = col[i];
        }
        if (dense_lu(f->S, f->spiv, k) != 0) {
            factor_release(f);
            logMessage(inst, fmi2Error, "fmi2DoStep: the constraint block for h = %.17g is singular.", h);
            return NULL;
        }
    }
    f->h = h;
    f->stamp = ++inst->clock;
    return f;
}

/* Solve [M, -G; Gc, 0] [s; hl] = [r1; r2] (r2 NULL means 0); s and r1 may alias; tmp has k entries */
/* the constraint part of kkt_solve: s = M^-1 r1 on entry */
static void kkt_correct(const phUnitData *d, const phFactor *f, const double *r2, double *s, double *hl,
                        double *tmp) {
    const int n = d->n, k = d->k;
    int i, j;
    if (k == 0) return;
    for (i = 0; i < k; i++) tmp[i] = r2 ? r2[i] : 0.0;
    coo_apply(&d->Gc, s, tmp, -1.0);
    dense_solve(f->S, f->spiv, k, tmp);
    for (j = 0; j < k; j++) {
        const double *z = f->Z + (size_t)j * (size_t)n;
        hl[j] = tmp[j];
        for (i = 0; i < n; i++) s[i] += z[i] * tmp[j];
    }
}

static void kkt_solve(const phInstance *inst, const phFactor *f, const double *r1, const double *r2,
                      double *s, double *hl, double *tmp) {
    if (s != r1) memcpy(s, r1, sizeof(double) * (size_t)inst->d->n);
    m_solve(inst, f, s);
    kkt_correct(inst->d, f, r2, s, hl, tmp);
}

/* d->refine steps of iterative refinement of the midpoint system with the same factors:
 * r = rhs - M sm (+ G hl), r2 = c2 - Gc sm, [sm; hl] += KKT^-1 [r; r2]; r, dhl (k) and tmp (2 k) are scratch */
static void refine_midpoint(const phInstance *inst, const phFactor *f, const double *rhs, const double *c2,
                            double *sm, double *hl, double *r, double *dhl, double *tmp) {
    const phUnitData *d = inst->d;
    const int n = d->n, k = d->k;
    int i, it;
    for (it = 0; it < d->refine; it++) {
        band_apply(f->Mb, n, band_kl(d), band_ku(d), sm, r);
        for (i = 0; i < n; i++) r[i] = rhs[i] - r[i];
        if (k) {
            double *r2 = tmp + k;
            coo_apply(&d->G, hl, r, 1.0);
            for (i = 0; i < k; i++) r2[i] = c2[i];
            coo_apply(&d->Gc, sm, r2, -1.0);
            kkt_solve(inst, f, r, r2, r, dhl, tmp);
            for (i = 0; i < k; i++) hl[i] += dhl[i];
        } else {
            kkt_solve(inst, f, r, NULL, r, dhl, tmp);
        }
        for (i = 0; i < n; i++) sm[i] += r[i];
    }
}

static int all_finite(const double *x, int n) {
    int i;
    for (i = 0; i < n; i++)
        if (!isfinite(x[i])) return 0;
    return 1;
}

/* v = [Cout [s; lam]; H; E_in; E_diss; E_ext] */
static void fill_outputs(const phUnitData *d, phState *st) {
    double *v = V_OF(st, d);
    memset(v, 0, sizeof(double) * (size_t)d->nlin);
    coo_apply(&d->Cout, S_OF(st, d), v, 1.0);   /* acts on [s; lam], contiguous in the state block */
    v[d->nlin] = st->H;
    v[d->nlin + 1] = st->E_in;
    v[d->nlin + 2] = st->E_diss;
    v[d->nlin + 3] = st->E_ext;
}

/* the port supply h y_mid^T u, and the gains' own supply h y_mid^T ((g - 1) .* u) added to *ext */
static double port_energy(const phUnitData *d, const phState *st, const double *ym, const double *u, double h,
                          double *ext) {
    double pw = 0.0;
    int i;
    for (i = 0; i < d->m; i++) pw += ym[i] * u[i];
    if (d->ngain) {
        const double *g = G_OF(st, d);
        double pe = 0.0;
        for (i = 0; i < d->m; i++) pe += ym[i] * ((g[i] - 1.0) * u[i]);
        *ext += h * pe;
    }
    return h * pw;
}

/* ------------------------------------------------------------- life cycle */
static void reset_state(phInstance *inst) {
    const phUnitData *d = inst->d;
    phState *st = inst->st;
    memset(st->values, 0, sizeof(double) * (size_t)st->nvalues);
    if (d->nic) memcpy(P_OF(st, d), d->ic_start, sizeof(double) * (size_t)d->nic);
    {
        int i;
        double *g = G_OF(st, d);
        for (i = 0; i < d->m; i++) g[i] = 1.0;
        for (i = 0; i < d->ngain; i++) g[d->gain_input[i]] = d->gain_start[i];
    }
    st->time = 0.0;
    st->E_in = st->E_diss = st->H = st->E_ext = 0.0;
    st->phase = phInstantiated;
}

const char *fmi2GetTypesPlatform(void) { return fmi2TypesPlatform; }

const char *fmi2GetVersion(void) { return fmi2Version; }

fmi2Component fmi2Instantiate(fmi2String instanceName, fmi2Type fmuType, fmi2String fmuGUID,
                              fmi2String fmuResourceLocation, const fmi2CallbackFunctions *functions,
                              fmi2Boolean visible, fmi2Boolean loggingOn) {
    const phUnitData *d = &PH_UNIT_DATA;
    phInstance tmp, *inst;
    size_t nvalues;
    (void)fmuResourceLocation;
    (void)visible;
    if (functions == NULL || functions->logger == NULL) return NULL;   /* nowhere to report anything */
    memset(&tmp, 0, sizeof tmp);
    tmp.logger = functions->logger;
    tmp.env = functions->componentEnvironment;
    tmp.name = (char *)(instanceName ? instanceName : "?");
    if (instanceName == NULL || instanceName[0] == '\0') {
        logNew(&tmp, fmi2Error, "fmi2Instantiate: instanceName must be a non-empty string.");
        return NULL;
    }
    if (fmuType != fmi2CoSimulation) {
        logNew(&tmp, fmi2Error, "fmi2Instantiate: %s supports co-simulation only (fmuType = fmi2CoSimulation).",
                   d->kind);
        return NULL;
    }
    if (fmuGUID == NULL || strcmp(fmuGUID, d->guid) != 0) {
        logNew(&tmp, fmi2Error, "fmi2Instantiate: expected GUID %s but was %s.", d->guid,
                   fmuGUID ? fmuGUID : "NULL");
        return NULL;
    }
    inst = (phInstance *)calloc(1, sizeof *inst);
    if (inst == NULL) {
        logNew(&tmp, fmi2Error, "fmi2Instantiate: out of memory.");
        return NULL;
    }
    *inst = tmp;
    inst->d = d;
    inst->logging = loggingOn != fmi2False;
    inst->nv = d->nlin + 4;
    nvalues = (size_t)d->n + (size_t)d->k + 2 * (size_t)d->m + (size_t)d->nic + (size_t)inst->nv;
    inst->state_size = sizeof(phState) + nvalues * sizeof(double);
    inst->name = (char *)malloc(strlen(instanceName) + 1);
    inst->st = (phState *)calloc(1, inst->state_size);
    inst->work = (double *)calloc(8 * (size_t)d->n + 5 * (size_t)d->k + 1, sizeof(double));
    if (inst->name == NULL || inst->st == NULL || inst->work == NULL) {
        free(inst->name);
        free(inst->st);
        free(inst->work);
        free(inst);
        logNew(&tmp, fmi2Error, "fmi2Instantiate: out of memory.");
        return NULL;
    }
    if (!live_add(inst)) {
        free(inst->name);
        free(inst->st);
        free(inst->work);
        free(inst);
        logNew(&tmp, fmi2Error, "fmi2Instantiate: out of memory.");
        return NULL;
    }
    strcpy(inst->name, instanceName);
    inst->st->magic = PH_STATE_MAGIC;
    inst->st->layout = PH_STATE_LAYOUT;
    inst->st->size = (unsigned long)inst->state_size;
    strncpy(inst->st->guid, d->guid, sizeof inst->st->guid - 1);
    strncpy(inst->st->kind, d->kind, sizeof inst->st->kind - 1);
    inst->st->nvalues = (int)nvalues;
    inst->m0diag = diagonal_of(&d->M0, d->n);
    inst->pdiag = diagonal_of(&d->P, d->n);
    if (!d->pivot) {
        const phBand bd = tw_layout(d->n, d->kl > d->ku ? d->kl : d->ku);
        inst->bandK = bd.K;
        inst->bandp = bd.p;
        inst->bandw = bd.w;
        if (d->refine > 0 && bd.K <= 4) {   /* M1 as a band for the refinement residual */
            const int W = 2 * bd.K + 1;
            int q;
            inst->m1band = (double *)calloc((size_t)d->n * (size_t)W, sizeof(double));
            if (inst->m1band == NULL) {
                logNew(&tmp, fmi2Error, "fmi2Instantiate: out of memory.");
                fmi2FreeInstance(inst);
                return NULL;
            }
            for (q = 0; q < d->M1.nnz; q++) {
                const int r = d->M1.row[q], col = d->M1.col[q];
                if (col - r > bd.K || r - col > bd.K) {   /* not banded: the generic step (factor() reports it) */
                    free(inst->m1band);
                    inst->m1band = NULL;
                    break;
                }
                inst->m1band[r * W + (col - r + bd.K)] += d->M1.val[q];
            }
        }
    }
    reset_state(inst);
    return inst;
}

void fmi2FreeInstance(fmi2Component c) {
    phInstance *inst = (phInstance *)c;
    int i;
    if (!live_remove(inst)) return;   /* NULL, unknown or already freed: nothing to do */
    for (i = 0; i < PH_CACHE; i++) factor_release(&inst->cache[i]);
    free(inst->m1band);
    free(inst->work);
    free(inst->st);
    free(inst->name);
    free(inst);
}

fmi2Status fmi2SetDebugLogging(fmi2Component c, fmi2Boolean loggingOn, size_t nCategories,
                               const fmi2String categories[]) {
    phInstance *inst = (phInstance *)c;
    const phUnitData *d;
    size_t i;
    int j;
    if (!live(inst)) return fmi2Error;
    d = inst->d;
    if (nCategories > 0 && categories == NULL) {
        logMessage(inst, fmi2Error, "fmi2SetDebugLogging: categories must not be NULL when nCategories = %lu.",
                   (unsigned long)nCategories);
        return fmi2Error;
    }
    for (i = 0; i < nCategories; i++) {
        int found = 0;
        for (j = 0; j < d->ncat; j++)
            if (categories[i] != NULL && strcmp(categories[i], d->categories[j]) == 0) found = 1;
        if (!found) {
            logMessage(inst, fmi2Error, "fmi2SetDebugLogging: unknown log category '%s' (see LogCategories in "
                       "modelDescription.xml).", categories[i] ? categories[i] : "NULL");
            return fmi2Error;
        }
    }
    inst->logging = loggingOn != fmi2False;
    return fmi2OK;
}

fmi2Status fmi2SetupExperiment(fmi2Component c, fmi2Boolean toleranceDefined, fmi2Real tolerance,
                               fmi2Real startTime, fmi2Boolean stopTimeDefined, fmi2Real stopTime) {
    phInstance *inst = (phInstance *)c;
    (void)toleranceDefined;
    (void)tolerance;
    ASSERT_STATE(SetupExperiment);
    if (!isfinite(startTime)) {
        logMessage(inst, fmi2Error, "fmi2SetupExperiment: startTime must be finite; got %g.", startTime);
        return fmi2Error;
    }
    if (stopTimeDefined && !(stopTime >= startTime)) {
        logMessage(inst, fmi2Error, "fmi2SetupExperiment: stopTime = %.16g must be >= startTime = %.16g.", stopTime,
                   startTime);
        return fmi2Error;
    }
    inst->st->time = startTime;
    return fmi2OK;
}

fmi2Status fmi2EnterInitializationMode(fmi2Component c) {
    phInstance *inst = (phInstance *)c;
    ASSERT_STATE(EnterInitializationMode);
    inst->st->phase = phInitializationMode;
    return fmi2OK;
}

fmi2Status fmi2ExitInitializationMode(fmi2Component c) {
    phInstance *inst = (phInstance *)c;
    const phUnitData *d;
    phState *st;
    double *s;
    ASSERT_STATE(ExitInitializationMode);
    d = inst->d;
    st = inst->st;
    s = inst->work;
    memset(s, 0, sizeof(double) * (size_t)d->n);
    coo_apply(&d->S0, P_OF(st, d), s, 1.0);
    if (!all_finite(s, d->n) || !isfinite(0.5 * coo_quad(&d->P, s))) {
        logMessage(inst, fmi2Error, "fmi2ExitInitializationMode: the initial state from the initial-condition "
                   "parameters overflows; state unchanged.");
        return fmi2Error;
    }
    memcpy(S_OF(st, d), s, sizeof(double) * (size_t)d->n);
    if (d->k) {
        double *lam = LAM_OF(st, d);
        memset(lam, 0, sizeof(double) * (size_t)d->k);
        coo_apply(&d->Ls, S_OF(st, d), lam, 1.0);
        if (d->ngain) {   /* the applied input g .* u */
            const double *g = G_OF(st, d), *u = U_OF(st, d);
            int q;
            for (q = 0; q < d->Lu.nnz; q++) lam[d->Lu.row[q]] += d->Lu.val[q] * (g[d->Lu.col[q]] * u[d->Lu.col[q]]);
        } else {
            coo_apply(&d->Lu, U_OF(st, d), lam, 1.0);
        }
    }
    st->H = 0.5 * coo_quad(&d->P, S_OF(st, d));
    st->E_in = st->E_diss = st->E_ext = 0.0;
    fill_outputs(d, st);
    st->phase = phStepComplete;
    return fmi2OK;
}

fmi2Status fmi2Terminate(fmi2Component c) {
    phInstance *inst = (phInstance *)c;
    ASSERT_STATE(Terminate);
    inst->st->phase = phTerminated;
    return fmi2OK;
}

fmi2Status fmi2Reset(fmi2Component c) {
    phInstance *inst = (phInstance *)c;
    ASSERT_STATE(Reset);
    reset_state(inst);
    return fmi2OK;
}

/* ------------------------------------------------------------ get and set */
static int check_vr(phInstance *inst, const char *f, fmi2ValueReference vr, int type) {
    const phUnitData *d = inst->d;
    static const char *const tname[] = {"none", "Real", "Integer", "Boolean", "String"};
    if (vr >= (fmi2ValueReference)d->nvr || d->vr_type[vr] == PH_NONE) {
        logMessage(inst, fmi2Error, "%s: unknown value reference %u (this unit has 0 .. %d).", f, vr, d->nvr - 1);
        return 0;
    }
    if (d->vr_type[vr] != type) {
        logMessage(inst, fmi2Error, "%s: variable %s (value reference %u) is of type %s.", f, d->vr_name[vr], vr,
                   tname[(int)d->vr_type[vr]]);
        return 0;
    }
    return 1;
}

fmi2Status fmi2GetReal(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2Real value[]) {
    phInstance *inst = (phInstance *)c;
    const phUnitData *d;
    size_t i;
    ASSERT_STATE(GetReal);
    if (nvr == 0) return fmi2OK;
    CHECK_NOT_NULL(GetReal, vr);
    CHECK_NOT_NULL(GetReal, value);
    d = inst->d;
    for (i = 0; i < nvr; i++)
        if (!check_vr(inst, "fmi2GetReal", vr[i], PH_REAL)) return fmi2Error;
    for (i = 0; i < nvr; i++) {
        const int idx = d->vr_index[vr[i]];
        switch (d->vr_role[vr[i]]) {
        case PH_INPUT: value[i] = U_OF(inst->st, d)[idx]; break;
        case PH_OUTPUT: value[i] = V_OF(inst->st, d)[idx]; break;
        case PH_IC: value[i] = P_OF(inst->st, d)[idx]; break;
        case PH_GAIN: value[i] = G_OF(inst->st, d)[idx]; break;
        default: value[i] = d->const_real[idx]; break;
        }
    }
    return fmi2OK;
}

fmi2Status fmi2GetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2Integer value[]) {
    phInstance *inst = (phInstance *)c;
    size_t i;
    ASSERT_STATE(GetInteger);
    if (nvr == 0) return fmi2OK;
    CHECK_NOT_NULL(GetInteger, vr);
    CHECK_NOT_NULL(GetInteger, value);
    for (i = 0; i < nvr; i++)
        if (!check_vr(inst, "fmi2GetInteger", vr[i], PH_INTEGER)) return fmi2Error;
    for (i = 0; i < nvr; i++) value[i] = inst->d->const_int[inst->d->vr_index[vr[i]]];
    return fmi2OK;
}

fmi2Status fmi2GetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2Boolean value[]) {
    phInstance *inst = (phInstance *)c;
    size_t i;
    ASSERT_STATE(GetBoolean);
    if (nvr == 0) return fmi2OK;
    CHECK_NOT_NULL(GetBoolean, vr);
    CHECK_NOT_NULL(GetBoolean, value);
    for (i = 0; i < nvr; i++)
        if (!check_vr(inst, "fmi2GetBoolean", vr[i], PH_BOOLEAN)) return fmi2Error;
    return fmi2Error;  /* not reached: the units have no Boolean variables */
}

fmi2Status fmi2GetString(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2String value[]) {
    phInstance *inst = (phInstance *)c;
    size_t i;
    ASSERT_STATE(GetString);
    if (nvr == 0) return fmi2OK;
    CHECK_NOT_NULL(GetString, vr);
    CHECK_NOT_NULL(GetString, value);
    for (i = 0; i < nvr; i++)
        if (!check_vr(inst, "fmi2GetString", vr[i], PH_STRING)) return fmi2Error;
    for (i = 0; i < nvr; i++) value[i] = inst->d->const_str[inst->d->vr_index[vr[i]]];
    return fmi2OK;
}

fmi2Status fmi2SetReal(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2Real value[]) {
    phInstance *inst = (phInstance *)c;
    const phUnitData *d;
    size_t i;
    ASSERT_STATE(SetReal);
    if (nvr == 0) return fmi2OK;
    CHECK_NOT_NULL(SetReal, vr);
    CHECK_NOT_NULL(SetReal, value);
    d = inst->d;
    for (i = 0; i < nvr; i++) {   /* every check first: a refused call sets nothing */
        const fmi2ValueReference r = vr[i];
        int role;
        if (!check_vr(inst, "fmi2SetReal", r, PH_REAL)) return fmi2Error;
        role = d->vr_role[r];
        if (role == PH_OUTPUT) {
            logMessage(inst, fmi2Error, "fmi2SetReal: %s is an output and cannot be set.", d->vr_name[r]);
            return fmi2Error;
        }
        if (!isfinite(value[i])) {
            logMessage(inst, fmi2Error, "fmi2SetReal: %s = %g is not finite; nothing set, state unchanged.",
                       d->vr_name[r], value[i]);
            return fmi2Error;
        }
        if (role != PH_INPUT && !(inst->st->phase & (phInstantiated | phInitializationMode))) {
            logMessage(inst, fmi2Error, "fmi2SetReal: parameter %s can only be set before "
                       "fmi2ExitInitializationMode.", d->vr_name[r]);
            return fmi2Error;
        }
        if (role == PH_CONST && value[i] != d->const_real[d->vr_index[r]]) {
            logMessage(inst, fmi2Error, "fmi2SetReal: parameter %s is a constant of this native build (%.17g); got "
                       "%.17g. Rebuild the FMU for the new value (python -m orchestrator build --backend native).",
                       d->vr_name[r], d->const_real[d->vr_index[r]], value[i]);
            return fmi2Error;
        }
    }
    for (i = 0; i < nvr; i++) {
        const int idx = d->vr_index[vr[i]];
        if (d->vr_role[vr[i]] == PH_INPUT) U_OF(inst->st, d)[idx] = value[i];
        else if (d->vr_role[vr[i]] == PH_IC) P_OF(inst->st, d)[idx] = value[i];
        else if (d->vr_role[vr[i]] == PH_GAIN) G_OF(inst->st, d)[idx] = value[i];
    }
    return fmi2OK;
}

fmi2Status fmi2SetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2Integer value[]) {
    phInstance *inst = (phInstance *)c;
    const phUnitData *d;
    size_t i;
    ASSERT_STATE(SetInteger);
    if (nvr == 0) return fmi2OK;
    CHECK_NOT_NULL(SetInteger, vr);
    CHECK_NOT_NULL(SetInteger, value);
    d = inst->d;
    for (i = 0; i < nvr; i++) {
        if (!check_vr(inst, "fmi2SetInteger", vr[i], PH_INTEGER)) return fmi2Error;
        if (value[i] != d->const_int[d->vr_index[vr[i]]]) {
            logMessage(inst, fmi2Error, "fmi2SetInteger: parameter %s is a constant of this native build (%d); got %d. "
                       "Rebuild the FMU for the new value (python -m orchestrator build --backend native).",
                       d->vr_name[vr[i]], d->const_int[d->vr_index[vr[i]]], value[i]);
            return fmi2Error;
        }
    }
    return fmi2OK;
}

fmi2Status fmi2SetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2Boolean value[]) {
    phInstance *inst = (phInstance *)c;
    size_t i;
    ASSERT_STATE(SetBoolean);
    if (nvr == 0) return fmi2OK;
    CHECK_NOT_NULL(SetBoolean, vr);
    CHECK_NOT_NULL(SetBoolean, value);
    for (i = 0; i < nvr; i++)
        if (!check_vr(inst, "fmi2SetBoolean", vr[i], PH_BOOLEAN)) return fmi2Error;
    return fmi2Error;  /* not reached: the units have no Boolean variables */
}

fmi2Status fmi2SetString(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2String value[]) {
    phInstance *inst = (phInstance *)c;
    size_t i;
    ASSERT_STATE(SetString);
    if (nvr == 0) return fmi2OK;
    CHECK_NOT_NULL(SetString, vr);
    CHECK_NOT_NULL(SetString, value);
    for (i = 0; i < nvr; i++) {
        if (!check_vr(inst, "fmi2SetString", vr[i], PH_STRING)) return fmi2Error;
        logMessage(inst, fmi2Error, "fmi2SetString: %s is a constant and cannot be set.", inst->d->vr_name[vr[i]]);
        return fmi2Error;
    }
    return fmi2OK;
}

/* -------------------------------------------------------------- FMU state */
static int state_ok(phInstance *inst, const char *f, const phState *s) {
    if (s->magic != PH_STATE_MAGIC || s->layout != PH_STATE_LAYOUT) {
        logMessage(inst, fmi2Error, "%s: not an FMU state of this runtime (bad magic number or layout).", f);
        return 0;
    }
    if (strncmp(s->kind, inst->st->kind, sizeof s->kind) != 0) {
        logMessage(inst, fmi2Error, "%s: the FMU state belongs to unit kind '%.31s', this instance is '%s'.", f,
                   s->kind, inst->d->kind);
        return 0;
    }
    if (strncmp(s->guid, inst->st->guid, sizeof s->guid) != 0) {
        logMessage(inst, fmi2Error, "%s: the FMU state belongs to another build (GUID %.47s, this one is %s).", f,
                   s->guid, inst->d->guid);
        return 0;
    }
    if (s->size != inst->st->size || s->nvalues != inst->st->nvalues) {
        logMessage(inst, fmi2Error, "%s: the FMU state has %lu bytes, expected %lu.", f, s->size, inst->st->size);
        return 0;
    }
    return 1;
}

/* a state block from outside (fmi2SetFMUstate, fmi2DeSerializeFMUstate), checked field by field: its header
 * (state_ok), terminated strings, exactly one phase, finite time, energies and values */
static int state_valid(phInstance *inst, const char *f, const phState *s) {
    int i;
    if (memchr(s->guid, '\0', sizeof s->guid) == NULL || memchr(s->kind, '\0', sizeof s->kind) == NULL) {
        logMessage(inst, fmi2Error, "%s: not an FMU state of this runtime (unterminated GUID or kind).", f);
        return 0;
    }
    if (!state_ok(inst, f, s)) return 0;
    if (s->phase != phInstantiated && s->phase != phInitializationMode && s->phase != phStepComplete
        && s->phase != phTerminated) {
        logMessage(inst, fmi2Error, "%s: the FMU state has an invalid phase (%d); state refused.", f, s->phase);
        return 0;
    }
    if (!isfinite(s->time) || !isfinite(s->E_in) || !isfinite(s->E_diss) || !isfinite(s->H) || !isfinite(s->E_ext)) {
        logMessage(inst, fmi2Error, "%s: the FMU state has a non-finite time or energy (time %g, H %g, E_in %g, "
                   "E_diss %g, E_ext %g); state refused.", f, s->time, s->H, s->E_in, s->E_diss, s->E_ext);
        return 0;
    }
    for (i = 0; i < s->nvalues; i++) {
        if (!isfinite(s->values[i])) {
            logMessage(inst, fmi2Error, "%s: value %d of the FMU state is not finite (%g); state refused.", f, i,
                       s->values[i]);
            return 0;
        }
    }
    return 1;
}

fmi2Status fmi2GetFMUstate(fmi2Component c, fmi2FMUstate *FMUstate) {
    phInstance *inst = (phInstance *)c;
    phState *copy;
    ASSERT_STATE(GetFMUstate);
    CHECK_NOT_NULL(GetFMUstate, FMUstate);
    copy = (phState *)*FMUstate;
    if (copy != NULL && !state_ok(inst, "fmi2GetFMUstate", copy)) return fmi2Error;
    if (copy == NULL) {   /* a given state is overwritten in place (FMI 2.0, 2.1.8) */
        copy = (phState *)malloc(inst->state_size);
        if (copy == NULL) {
            logMessage(inst, fmi2Error, "fmi2GetFMUstate: out of memory.");
            return fmi2Error;
        }
    }
    memcpy(copy, inst->st, inst->state_size);
    *FMUstate = copy;
    return fmi2OK;
}

fmi2Status fmi2SetFMUstate(fmi2Component c, fmi2FMUstate FMUstate) {
    phInstance *inst = (phInstance *)c;
    ASSERT_STATE(SetFMUstate);
    CHECK_NOT_NULL(SetFMUstate, FMUstate);
    if (!state_valid(inst, "fmi2SetFMUstate", (const phState *)FMUstate)) return fmi2Error;
    memcpy(inst->st, FMUstate, inst->state_size);
    return fmi2OK;
}

fmi2Status fmi2FreeFMUstate(fmi2Component c, fmi2FMUstate *FMUstate) {
    phInstance *inst = (phInstance *)c;
    if (!live(inst)) return fmi2Error;
    CHECK_NOT_NULL(FreeFMUstate, FMUstate);
    free(*FMUstate);
    *FMUstate = NULL;
    return fmi2OK;
}

fmi2Status fmi2SerializedFMUstateSize(fmi2Component c, fmi2FMUstate FMUstate, size_t *size) {
    phInstance *inst = (phInstance *)c;
    if (!live(inst)) return fmi2Error;
    CHECK_NOT_NULL(SerializedFMUstateSize, FMUstate);
    CHECK_NOT_NULL(SerializedFMUstateSize, size);
    if (!state_ok(inst, "fmi2SerializedFMUstateSize", (const phState *)FMUstate)) return fmi2Error;
    *size = inst->state_size;
    return fmi2OK;
}

fmi2Status fmi2SerializeFMUstate(fmi2Component c, fmi2FMUstate FMUstate, fmi2Byte serializedState[], size_t size) {
    phInstance *inst = (phInstance *)c;
    if (!live(inst)) return fmi2Error;
    CHECK_NOT_NULL(SerializeFMUstate, FMUstate);
    CHECK_NOT_NULL(SerializeFMUstate, serializedState);
    if (!state_ok(inst, "fmi2SerializeFMUstate", (const phState *)FMUstate)) return fmi2Error;
    if (size != inst->state_size) {
        logMessage(inst, fmi2Error, "fmi2SerializeFMUstate: size must be %lu (fmi2SerializedFMUstateSize); got %lu.",
                   (unsigned long)inst->state_size, (unsigned long)size);
        return fmi2Error;
    }
    memcpy(serializedState, FMUstate, size);
    return fmi2OK;
}

fmi2Status fmi2DeSerializeFMUstate(fmi2Component c, const fmi2Byte serializedState[], size_t size,
                                   fmi2FMUstate *FMUstate) {
    phInstance *inst = (phInstance *)c;
    phState *copy;
    if (!live(inst)) return fmi2Error;
    CHECK_NOT_NULL(DeSerializeFMUstate, serializedState);
    CHECK_NOT_NULL(DeSerializeFMUstate, FMUstate);
    if (size != inst->state_size) {
        logMessage(inst, fmi2Error, "fmi2DeSerializeFMUstate: the serialised state has %lu bytes, expected %lu "
                   "(another unit kind or build?).", (unsigned long)size, (unsigned long)inst->state_size);
        return fmi2Error;
    }
    copy = (phState *)malloc(size);
    if (copy == NULL) {
        logMessage(inst, fmi2Error, "fmi2DeSerializeFMUstate: out of memory.");
        return fmi2Error;
    }
    memcpy(copy, serializedState, size);
    if (!state_valid(inst, "fmi2DeSerializeFMUstate", copy)) {
        free(copy);
        return fmi2Error;
    }
    *FMUstate = copy;
    return fmi2OK;
}

fmi2Status fmi2GetDirectionalDerivative(fmi2Component c, const fmi2ValueReference vUnknown_ref[], size_t nUnknown,
                                        const fmi2ValueReference vKnown_ref[], size_t nKnown,
                                        const fmi2Real dvKnown[], fmi2Real dvUnknown[]) {
    (void)vUnknown_ref; (void)nUnknown; (void)vKnown_ref; (void)nKnown; (void)dvKnown; (void)dvUnknown;
    logMessage((phInstance *)c, fmi2Error, "fmi2GetDirectionalDerivative: not provided by this FMU "
               "(providesDirectionalDerivative = false).");
    return fmi2Error;
}

/* ---------------------------------------------------------- co-simulation */
fmi2Status fmi2SetRealInputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                                       const fmi2Integer order[], const fmi2Real value[]) {
    (void)vr; (void)nvr; (void)order; (void)value;
    logMessage((phInstance *)c, fmi2Error, "fmi2SetRealInputDerivatives: inputs are held over a step "
               "(canInterpolateInputs = false).");
    return fmi2Error;
}

fmi2Status fmi2GetRealOutputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                                        const fmi2Integer order[], fmi2Real value[]) {
    (void)vr; (void)nvr; (void)order; (void)value;
    logMessage((phInstance *)c, fmi2Error, "fmi2GetRealOutputDerivatives: not provided (maxOutputDerivativeOrder = 0).");
    return fmi2Error;
}

/* r = rh - (M0 sm + h M1 sm) with M0 diagonal and M1 a band of half-width K (the refinement residual);
 * the products of a row in the order of its columns, as coo_apply would sum them */
static inline void residual_k(const double *m1, const double *m0, int n, double h, const double *rh, const double *sm,
                              double *r, const int K) {
    const int W = 2 * K + 1;
    int i, q;
    for (i = 0; i < n; i++) {
        const double *ai = m1 + i * W + K - i;   /* ai[j] = M1(i, j) */
        double t = 0.0;
        if (i >= K && i + K < n) {
            for (q = i - K; q <= i + K; q++) t += ai[q] * sm[q];
        } else {
            for (q = i - K > 0 ? i - K : 0; q <= (i + K < n - 1 ? i + K : n - 1); q++) t += ai[q] * sm[q];
        }
        r[i] = rh[i] - (m0[i] * sm[i] + h * t);
    }
}

static void residual(const phInstance *inst, double h, const double *rh, const double *sm, double *r) {
    const int n = inst->d->n;
    switch (inst->bandK) {
    case 1: residual_k(inst->m1band, inst->m0diag, n, h, rh, sm, r, 1); break;
    case 2: residual_k(inst->m1band, inst->m0diag, n, h, rh, sm, r, 2); break;
    case 3: residual_k(inst->m1band, inst->m0diag, n, h, rh, sm, r, 3); break;
    default: residual_k(inst->m1band, inst->m0diag, n, h, rh, sm, r, 4); break;
    }
}

/* The step on the band path (M0 and P diagonal), in as few passes over the unknowns as possible: the
 * right-hand side M0 s0 + (h/2) B u is formed inside the forward sweep (B u is kept in a buffer that is
 * zero outside the rows of B), and without a constraint the new state s1 = 2 sm - s0 and its energy
 * H = 1/2 s1^T P s1 are formed inside the (last) backward sweep; with refinement the residual comes from
 * M0 and the band of M1, with a constraint the correction and H follow in one pass.  s0 is overwritten,
 * so a copy of it is kept (written during the forward sweep) for a refused step.  A state entry that is
 * not finite makes its term s1[i] (P[i] s1[i]) and so H non-finite, so checking H checks s1. */
static fmi2Status band_step(phInstance *inst, const phFactor *f, double t, double h) {
    const phUnitData *d = inst->d;
    phState *st = inst->st;
    const phBand bd = band_of(inst);
    const int n = d->n, k = d->k;
    double *s0 = S_OF(st, d), *u = U_OF(st, d);
    double *sm = inst->work, *bk = sm + n, *rh = bk + n, *r = rh + n, *ym = r + n;   /* ym: m <= n entries */
    double *hl = inst->work + 7 * (size_t)n, *dhl = hl + k, *c2 = dhl + k, *tmp = c2 + k;
    double *bu = inst->work + 7 * (size_t)n + 5 * (size_t)k;
    double H, E_in, E_diss, E_ext = st->E_ext;
    int i, q;
    if (d->ngain) {
        const double *g = G_OF(st, d);
        for (q = 0; q < d->B.nnz; q++) bu[d->B.row[q]] += d->B.val[q] * (g[d->B.col[q]] * u[d->B.col[q]]);
    } else {
        for (q = 0; q < d->B.nnz; q++) bu[d->B.row[q]] += d->B.val[q] * u[d->B.col[q]];
    }
    if (k) {
        memset(c2, 0, sizeof(double) * (size_t)k);
        coo_apply(&d->Gc, s0, c2, 0.5);
    }
    tw_forward(&bd, f->lu, NULL, inst->m0diag, s0, bu, 0.5 * h, bk, d->refine ? rh : NULL, sm);
    for (q = 0; q < d->B.nnz; q++) bu[d->B.row[q]] = 0.0;
    if (k == 0 && d->refine == 0) {
        H = 0.5 * tw_backward(&bd, f->lu, sm, NULL, s0, inst->pdiag);
    } else if (k == 0) {   /* refinement: the residual from M0 (diagonal) and M1, the last sweep fused */
        int it;
        (void)tw_backward(&bd, f->lu, sm, NULL, NULL, NULL);
        H = 0.0;
        for (it = 0; it < d->refine; it++) {
            residual(inst, h, rh, sm, r);
            tw_forward(&bd, f->lu, r, NULL, NULL, NULL, 0.0, NULL, NULL, r);
            if (it + 1 < d->refine) {
                (void)tw_backward(&bd, f->lu, r, NULL, NULL, NULL);
                for (i = 0; i < n; i++) sm[i] += r[i];
            } else {
                H = 0.5 * tw_backward(&bd, f->lu, r, sm, s0, inst->pdiag);
            }
        }
    } else {   /* the constraint correction and its refinement need the whole of M^-1 rhs first */
        double h4[4] = {0.0, 0.0, 0.0, 0.0};
        (void)tw_backward(&bd, f->lu, sm, NULL, NULL, NULL);
        kkt_correct(d, f, c2, sm, hl, tmp);
        refine_midpoint(inst, f, rh, c2, sm, hl, r, dhl, tmp);
        for (i = 0; i < n; i++) {
            const double s1 = 2.0 * sm[i] - s0[i];
            s0[i] = s1;
            h4[i & 3] += s1 * (inst->pdiag[i] * s1);
        }
        H = 0.5 * ((h4[0] + h4[1]) + (h4[2] + h4[3]));
    }
    memset(ym, 0, sizeof(double) * (size_t)d->m);
    coo_apply(&d->Yo, sm, ym, 1.0);
    E_in = st->E_in + port_energy(d, st, ym, u, h, &E_ext);
    E_diss = d->D.nnz ? st->E_diss + h * coo_quad(&d->D, sm) : st->E_diss;
    for (i = 0; i < k; i++) hl[i] = 2.0 * hl[i] / h;
    if (!isfinite(H) || !all_finite(hl, k) || !isfinite(E_in) || !isfinite(E_diss) || !isfinite(E_ext)) {
        memcpy(s0, bk, sizeof(double) * (size_t)n);
        logMessage(inst, fmi2Error, "fmi2DoStep: the step from t = %.16g with h = %.16g overflows (the state or its "
                   "energy would not be finite); step refused, state unchanged.", t, h);
        return fmi2Error;
    }
    if (k) memcpy(LAM_OF(st, d), hl, sizeof(double) * (size_t)k);
    st->H = H;
    st->E_in = E_in;
    st->E_diss = E_diss;
    st->E_ext = E_ext;
    st->time = t + h;
    fill_outputs(d, st);
    return fmi2OK;
}

fmi2Status fmi2DoStep(fmi2Component c, fmi2Real currentCommunicationPoint, fmi2Real communicationStepSize,
                      fmi2Boolean noSetFMUStatePriorToCurrentPoint) {
    phInstance *inst = (phInstance *)c;
    const phUnitData *d;
    phState *st;
    phFactor *f;
    const double t = currentCommunicationPoint, h = communicationStepSize;
    double *s0, *u, *rhs, *s1, *r, *sm, *hl, *dhl, *c2, *tmp, *ym;
    double H, E_in, E_diss, E_ext;
    int i, n, k;
    (void)noSetFMUStatePriorToCurrentPoint;
    ASSERT_STATE(DoStep);
    d = inst->d;
    st = inst->st;
    n = d->n;
    k = d->k;
    if (!(isfinite(h) && h > 0.0)) {
        logMessage(inst, fmi2Error, "fmi2DoStep: communicationStepSize must be a finite number > 0; got %.17g; "
                   "state unchanged.", h);
        return fmi2Error;
    }
    if (!isfinite(t) || fabs(t - st->time) > PH_TIME_TOL * (fabs(st->time) > 1.0 ? fabs(st->time) : 1.0)) {
        logMessage(inst, fmi2Error, "fmi2DoStep: expected currentCommunicationPoint = %.16g but was %.16g; "
                   "state unchanged.", st->time, t);
        return fmi2Error;
    }
    s0 = S_OF(st, d);
    u = U_OF(st, d);
    if (!all_finite(u, d->m)) {   /* fmi2SetReal refuses these already; kept for states set from outside */
        logMessage(inst, fmi2Error, "fmi2DoStep: an input is not finite; state unchanged.");
        return fmi2Error;
    }
    f = factor(inst, h);
    if (f == NULL) return fmi2Error;
    if (!d->pivot && inst->m0diag && inst->pdiag && inst->bandK <= 4 && (d->refine == 0 || inst->m1band))
        return band_step(inst, f, t, h);
    rhs = inst->work;
    s1 = rhs + n;
    r = s1 + n;
    sm = r + n;
    ym = sm + n;   /* m <= n entries used */
    hl = inst->work + 7 * (size_t)n;
    dhl = hl + k;
    c2 = dhl + k;
    tmp = c2 + k;
    /* the midpoint sm = (s0 + s1)/2 solves M(h) sm - G hl = M0 s0 + (h/2) B u, Gc sm = Gc s0 / 2 with
     * hl = (h/2) lam (the step equation with s1 = 2 sm - s0): no product with M(h) when not refining */
    memset(r, 0, sizeof(double) * (size_t)n);
    if (d->ngain) {   /* the applied input g .* u */
        const double *g = G_OF(st, d);
        int q;
        for (q = 0; q < d->B.nnz; q++) r[d->B.row[q]] += d->B.val[q] * (g[d->B.col[q]] * u[d->B.col[q]]);
    } else {
        coo_apply(&d->B, u, r, 1.0);
    }
    if (inst->m0diag) {
        for (i = 0; i < n; i++) rhs[i] = inst->m0diag[i] * s0[i] + (0.5 * h) * r[i];
    } else {
        memset(rhs, 0, sizeof(double) * (size_t)n);
        coo_apply(&d->M0, s0, rhs, 1.0);
        for (i = 0; i < n; i++) rhs[i] += (0.5 * h) * r[i];
    }
    if (k) {
        memset(c2, 0, sizeof(double) * (size_t)k);
        coo_apply(&d->Gc, s0, c2, 0.5);
    }
    kkt_solve(inst, f, rhs, c2, sm, hl, tmp);
    refine_midpoint(inst, f, rhs, c2, sm, hl, r, dhl, tmp);
    for (i = 0; i < n; i++) s1[i] = 2.0 * sm[i] - s0[i];
    /* energy accounts from the midpoint */
    memset(ym, 0, sizeof(double) * (size_t)d->m);
    coo_apply(&d->Yo, sm, ym, 1.0);
    E_ext = st->E_ext;
    E_in = st->E_in + port_energy(d, st, ym, u, h, &E_ext);
    E_diss = d->D.nnz ? st->E_diss + h * coo_quad(&d->D, sm) : st->E_diss;
    H = energy_of(d, inst->pdiag, s1);
    for (i = 0; i < k; i++) hl[i] = 2.0 * hl[i] / h;
    if (!all_finite(s1, n) || !all_finite(hl, k) || !isfinite(H) || !isfinite(E_in) || !isfinite(E_diss)
        || !isfinite(E_ext)) {
        logMessage(inst, fmi2Error, "fmi2DoStep: the step from t = %.16g with h = %.16g overflows (the state or its "
                   "energy would not be finite); step refused, state unchanged.", t, h);
        return fmi2Error;
    }
    memcpy(s0, s1, sizeof(double) * (size_t)n);
    if (k) memcpy(LAM_OF(st, d), hl, sizeof(double) * (size_t)k);
    st->H = H;
    st->E_in = E_in;
    st->E_diss = E_diss;
    st->E_ext = E_ext;
    st->time = t + h;
    fill_outputs(d, st);
    return fmi2OK;
}

fmi2Status fmi2CancelStep(fmi2Component c) {
    logMessage((phInstance *)c, fmi2Error, "fmi2CancelStep: fmi2DoStep never returns fmi2Pending here "
               "(canRunAsynchronuously = false).");
    return fmi2Error;
}

fmi2Status fmi2GetStatus(fmi2Component c, const fmi2StatusKind s, fmi2Status *value) {
    phInstance *inst = (phInstance *)c;
    ASSERT_STATE(GetStatus);
    CHECK_NOT_NULL(GetStatus, value);
    if (s != fmi2DoStepStatus) {
        logMessage(inst, fmi2Error, "fmi2GetStatus: only fmi2DoStepStatus is a fmi2Status kind.");
        return fmi2Error;
    }
    *value = fmi2OK;   /* steps complete synchronously */
    return fmi2OK;
}

fmi2Status fmi2GetRealStatus(fmi2Component c, const fmi2StatusKind s, fmi2Real *value) {
    phInstance *inst = (phInstance *)c;
    ASSERT_STATE(GetStatus);
    CHECK_NOT_NULL(GetRealStatus, value);
    if (s != fmi2LastSuccessfulTime) {
        logMessage(inst, fmi2Error, "fmi2GetRealStatus: only fmi2LastSuccessfulTime is a Real status kind.");
        return fmi2Error;
    }
    *value = inst->st->time;
    return fmi2OK;
}

fmi2Status fmi2GetIntegerStatus(fmi2Component c, const fmi2StatusKind s, fmi2Integer *value) {
    (void)s; (void)value;
    logMessage((phInstance *)c, fmi2Error, "fmi2GetIntegerStatus: no Integer status kind is defined by FMI 2.0.");
    return fmi2Error;
}

fmi2Status fmi2GetBooleanStatus(fmi2Component c, const fmi2StatusKind s, fmi2Boolean *value) {
    phInstance *inst = (phInstance *)c;
    ASSERT_STATE(GetStatus);
    CHECK_NOT_NULL(GetBooleanStatus, value);
    if (s != fmi2Terminated) {
        logMessage(inst, fmi2Error, "fmi2GetBooleanStatus: only fmi2Terminated is a Boolean status kind.");
        return fmi2Error;
    }
    *value = fmi2False;   /* the unit never asks to end the simulation */
    return fmi2OK;
}

fmi2Status fmi2GetStringStatus(fmi2Component c, const fmi2StatusKind s, fmi2String *value) {
    (void)s; (void)value;
    logMessage((phInstance *)c, fmi2Error, "fmi2GetStringStatus: no asynchronous step, so no pending status text.");
    return fmi2Error;
}

/* -------------------------------------------- model exchange: not provided */
#define NO_MODEL_EXCHANGE(F)                                                                        \
    logMessage((phInstance *)c, fmi2Error, "fmi2" #F ": this FMU supports co-simulation only."); \
    return fmi2Error

fmi2Status fmi2EnterEventMode(fmi2Component c) { NO_MODEL_EXCHANGE(EnterEventMode); }

fmi2Status fmi2NewDiscreteStates(fmi2Component c, fmi2EventInfo *eventInfo) {
    (void)eventInfo;
    NO_MODEL_EXCHANGE(NewDiscreteStates);
}

fmi2Status fmi2EnterContinuousTimeMode(fmi2Component c) { NO_MODEL_EXCHANGE(EnterContinuousTimeMode); }

fmi2Status fmi2CompletedIntegratorStep(fmi2Component c, fmi2Boolean noSetFMUStatePriorToCurrentPoint,
                                       fmi2Boolean *enterEventMode, fmi2Boolean *terminateSimulation) {
    (void)noSetFMUStatePriorToCurrentPoint; (void)enterEventMode; (void)terminateSimulation;
    NO_MODEL_EXCHANGE(CompletedIntegratorStep);
}

fmi2Status fmi2SetTime(fmi2Component c, fmi2Real time) {
    (void)time;
    NO_MODEL_EXCHANGE(SetTime);
}

fmi2Status fmi2SetContinuousStates(fmi2Component c, const fmi2Real x[], size_t nx) {
    (void)x; (void)nx;
    NO_MODEL_EXCHANGE(SetContinuousStates);
}

fmi2Status fmi2GetDerivatives(fmi2Component c, fmi2Real derivatives[], size_t nx) {
    (void)derivatives; (void)nx;
    NO_MODEL_EXCHANGE(GetDerivatives);
}

fmi2Status fmi2GetEventIndicators(fmi2Component c, fmi2Real eventIndicators[], size_t ni) {
    (void)eventIndicators; (void)ni;
    NO_MODEL_EXCHANGE(GetEventIndicators);
}

fmi2Status fmi2GetContinuousStates(fmi2Component c, fmi2Real x[], size_t nx) {
    (void)x; (void)nx;
    NO_MODEL_EXCHANGE(GetContinuousStates);
}

fmi2Status fmi2GetNominalsOfContinuousStates(fmi2Component c, fmi2Real x_nominal[], size_t nx) {
    (void)x_nominal; (void)nx;
    NO_MODEL_EXCHANGE(GetNominalsOfContinuousStates);
}

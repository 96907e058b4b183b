/*
 * Data of one linear port-Hamiltonian unit for the FMI 2.0 runtime ph_unit.c.
 *
 * The unit is written for an unknown s (the co-energy e = Q x when Q is diagonal,
 * the state x otherwise) so that one implicit-midpoint step with held input u,
 * optional constraint forces G lam and constraint rows Gc s = 0 reads
 *
 *     (M0 + h M1) s1 = (M0 - h M1) s0 + h B (g .* u) + h G lam,    Gc s1 = 0,
 *
 * with x = M0 s (M0 = Q^-1 or I), e = E s, y = Yo s = B^T e,
 * H = 1/2 s^T P s and e^T R e = s^T D s; g are the input gains (1 unless set).  Every matrix is generated from the
 * Python model (fmus/native/generate.py) in sparse triplet form; this file
 * and ph_unit.c contain no model of their own.
 *
 * SPDX-License-Identifier: MIT
 */
#ifndef PH_UNIT_H
#define PH_UNIT_H

/* sparse matrix as triplets, applied as y[row] += val * x[col] in storage order */
typedef struct {
    int nnz;
    const int *row;
    const int *col;
    const double *val;
} phCoo;

/* variable types and roles (index tables by value reference) */
enum { PH_NONE = 0, PH_REAL = 1, PH_INTEGER = 2, PH_BOOLEAN = 3, PH_STRING = 4 };
enum {
    PH_INPUT = 1,    /* index into u */
    PH_OUTPUT = 2,   /* index into the output vector v = [Cout [s; lam]; H; E_in; E_diss] */
    PH_IC = 3,       /* initial-condition parameter: index into p, s0 = S0 p */
    PH_CONST = 4,    /* parameter or constant fixed by the build: index into const_real/int/str */
    PH_GAIN = 5      /* input gain parameter: index of the input it scales (the applied input is g u) */
};

typedef struct {
    const char *kind;        /* unit kind (model name), e.g. "Beam" */
    const char *guid;        /* GUID of the model description this data was built with */
    int n, m, k, nic, nlin;  /* unknowns, inputs, constraints, initial-condition parameters, linear outputs */
    int kl, ku;              /* lower and upper bandwidth of M(h) = M0 + h M1 */
    int pivot;               /* 0: banded LU without pivoting (positive definite symmetric part); 1: dense LU with partial pivoting */
    int refine;              /* steps of iterative refinement per step */
    phCoo M0, M1;            /* n x n */
    phCoo B;                 /* n x m */
    phCoo G;                 /* n x k constraint forces */
    phCoo Gc;                /* k x n constraint rows */
    phCoo P;                 /* n x n, H = 1/2 s^T P s */
    phCoo D;                 /* n x n, dissipated power s^T D s */
    phCoo Yo;                /* m x n, collocated outputs y = B^T e */
    phCoo S0;                /* n x nic, initial state */
    phCoo Ls, Lu;            /* k x n, k x m: multipliers before the first step, lam = Ls s + Lu u */
    phCoo Cout;              /* nlin x (n + k), linear outputs of [s; lam] */
    int nvr;                 /* value references 0 .. nvr - 1 */
    const signed char *vr_type;
    const signed char *vr_role;
    const int *vr_index;
    const char *const *vr_name;
    const double *ic_start;  /* nic start values of the initial-condition parameters */
    const double *const_real;
    const int *const_int;
    const char *const *const_str;
    int ncat;                /* log categories of the model description */
    const char *const *categories;
    int ngain;               /* input gains: the dynamics see B (g .* u), the port power stays y^T u */
    const int *gain_input;   /* ngain: the input each gain scales */
    const double *gain_start;
    int own_supply;          /* 1: output nlin + 3 is E_ext = sum h y_mid^T ((g - 1) .* u) */
} phUnitData;

extern const phUnitData PH_UNIT_DATA;

#endif /* PH_UNIT_H */

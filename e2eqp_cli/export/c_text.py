"""The fixed C99 source of `export --to c`: the dual active-set QP solver (Goldfarb–Idnani, see
`cgen`), the policy's readout and entry point (PFX: the name prefix), and the timing harness."""

from __future__ import annotations

SOLVER = r"""
/* ---------------------------------------------------------------- dual active-set QP */
/* the workspace (the caller's): J column-major, column j at J + j*NZ, J Jᵀ = H⁻¹, Jᵀ N_A = [R; 0];
   R upper triangular, column-major; act: constraint index, 0..NM-1 an inequality, NM + e the
   equality e (never dropped) */

#if NM && !SEPARABLE
/* d = Jᵀ G_c (row c of G, sparse) */
static void row_Jt(e2eqp_ws *w, int c) {
  int j, k;
  for (j = 0; j < NZ; ++j) {
    e2eqp_real acc = 0;
    const e2eqp_real *Jc = w->J + j * NZ;
    for (k = G_p[c]; k < G_p[c + 1]; ++k) acc += G_v[k] * Jc[G_c[k]];
    w->d[j] = acc;
  }
}

static e2eqp_real row_dot(int c, const e2eqp_real *x) {
  int k;
  e2eqp_real acc = 0;
  for (k = G_p[c]; k < G_p[c + 1]; ++k) acc += G_v[k] * x[G_c[k]];
  return acc;
}

static void rot_cols(e2eqp_ws *w, int j1, int j2, e2eqp_real c, e2eqp_real s) {
  e2eqp_real *a = w->J + j1 * NZ, *b = w->J + j2 * NZ;
  int i;
  for (i = 0; i < NZ; ++i) {
    e2eqp_real t1 = a[i], t2 = b[i];
    a[i] = c * t1 + s * t2;
    b[i] = -s * t1 + c * t2;
  }
}

/* the step for raising the multiplier of the constraint whose d = Jᵀa is in w->d:
   dz = −J[:, q:] d[q:],  r = R⁻¹ d[:q] (the active multipliers change by −t r); returns ‖d[q:]‖² */
static e2eqp_real direction(e2eqp_ws *w) {
  int q = w->nact, i, j;
  e2eqp_real nrm = 0;
  for (i = 0; i < NZ; ++i) w->dz[i] = 0;
  for (j = q; j < NZ; ++j) {
    const e2eqp_real *Jc = w->J + j * NZ;
    e2eqp_real dj = w->d[j];
    nrm += dj * dj;
    if (dj != 0) for (i = 0; i < NZ; ++i) w->dz[i] -= dj * Jc[i];
  }
  for (i = q - 1; i >= 0; --i) {
    e2eqp_real s = w->d[i];
    for (j = i + 1; j < q; ++j) s -= w->R[j * NZ + i] * w->r[j];
    w->r[i] = s / w->R[i * NZ + i];
  }
  return nrm;
}

/* make the constraint whose d is in w->d active (position nact): rotate d[q+1:] into d[q] */
static void add_active(e2eqp_ws *w, int c, e2eqp_real lam) {
  int q = w->nact, j, i;
  for (j = NZ - 1; j > q; --j) {
    e2eqp_real x = w->d[j - 1], y = w->d[j], h, cs, sn;
    if (y == 0) continue;
    h = SQRT(x * x + y * y);
    cs = x / h; sn = y / h;
    w->d[j - 1] = h; w->d[j] = 0;
    rot_cols(w, j - 1, j, cs, sn);
  }
  for (i = 0; i <= q; ++i) w->R[q * NZ + i] = w->d[i];
  w->act[q] = c; w->mu[q] = lam; w->nact = q + 1;
}

/* drop the active constraint at position k; Givens rotations restore the triangle */
static void drop_active(e2eqp_ws *w, int k) {
  int q = w->nact, j, i, l;
  for (j = k; j < q - 1; ++j) {
    for (i = 0; i <= j + 1; ++i) w->R[j * NZ + i] = w->R[(j + 1) * NZ + i];
    w->act[j] = w->act[j + 1]; w->mu[j] = w->mu[j + 1];
  }
  for (j = k; j < q - 1; ++j) {
    e2eqp_real x = w->R[j * NZ + j], y = w->R[j * NZ + j + 1], h, cs, sn;
    if (y == 0) continue;
    h = SQRT(x * x + y * y);
    cs = x / h; sn = y / h;
    for (l = j; l < q - 1; ++l) {
      e2eqp_real t1 = w->R[l * NZ + j], t2 = w->R[l * NZ + j + 1];
      w->R[l * NZ + j] = cs * t1 + sn * t2;
      w->R[l * NZ + j + 1] = -sn * t1 + cs * t2;
    }
    rot_cols(w, j, j + 1, cs, sn);
  }
  w->nact = q - 1;
}
#endif

/* w->z holds the equality-constrained minimizer (and w->h the right-hand side of Gz ≤ h):
   add the most violated inequality until none is (Goldfarb–Idnani); w->z is the solution */
static int qp_solve(e2eqp_ws *w, int *iterations) {
  int it = 0;
#if SEPARABLE
  /* min Σ ½H_kk z_k² + q_k z_k over a box: the clamp of the unconstrained minimizer in w->z */
  int c, pass;
  for (pass = 0; pass < 3; ++pass) {
    for (c = 0; c < NM; ++c) {
      int k = G_c[G_p[c]];
      e2eqp_real g = G_v[G_p[c]], bnd = w->h[c] / g;
      if (pass == 0 && g > 0 && w->z[k] > bnd) w->z[k] = bnd;       /* upper bounds */
      if (pass == 1 && g < 0 && w->z[k] < bnd) w->z[k] = bnd;       /* lower bounds */
      if (pass == 2 && (g * w->z[k] - w->h[c]) > TOL * hscale[c]) { *iterations = 1; return 2; }  /* lo > hi */
    }
  }
  it = 1;
#elif NM
  int i, j, k = 0;
  for (i = 0; i < NZ * NZ; ++i) w->J[i] = J0[i];
  for (j = 0; j < NP; ++j) {
    for (i = 0; i <= j; ++i) w->R[j * NZ + i] = R0[k++];
    w->act[j] = NM + j; w->mu[j] = 0;
  }
  w->nact = NP;
  for (i = 0; i < NM; ++i) w->on[i] = 0;
  for (;;) {
    int p = -1;
    e2eqp_real worst = TOL, vp, lam = 0;
    for (i = 0; i < NM; ++i) {
      e2eqp_real v;
      if (w->on[i]) continue;
      v = (row_dot(i, w->z) - w->h[i]) / hscale[i];
      if (v > worst) { worst = v; p = i; }
    }
    if (p < 0) break;
    vp = row_dot(p, w->z) - w->h[p];
    for (;;) {
      e2eqp_real nrm, dn = 0, t1 = -1, t2 = -1, t;
      int k1 = -1;
      if (++it > E2EQP_MAXIT) { *iterations = it; return 1; }
      row_Jt(w, p);
      for (j = 0; j < NZ; ++j) dn += w->d[j] * w->d[j];
      nrm = direction(w);
      if (nrm > DEP * dn) t2 = vp / nrm;  /* else: the normal depends on the active ones */
      for (j = NP; j < w->nact; ++j) {
        if (w->r[j] <= 0) continue;
        if (t1 < 0 || w->mu[j] / w->r[j] < t1) { t1 = w->mu[j] / w->r[j]; k1 = j; }
      }
      if (t2 < 0 && t1 < 0) { *iterations = it; return 2; }
      t = (t2 >= 0 && (t1 < 0 || t2 <= t1)) ? t2 : t1;
      if (t2 >= 0) {
        for (j = 0; j < NZ; ++j) w->z[j] += t * w->dz[j];
        vp -= t * nrm;
      }
      for (j = 0; j < w->nact; ++j) w->mu[j] -= t * w->r[j];
      lam += t;
      if (t == t2) {
        add_active(w, p, lam);
        w->on[p] = 1;
        break;
      }
      w->on[w->act[k1]] = 0;
      drop_active(w, k1);
    }
  }
#endif
  *iterations = it;
  return 0;
}
"""

READOUT = r"""
/* ---------------------------------------------------------------- the policy */
static void readout(const e2eqp_real *z, const e2eqp_real *phi, e2eqp_real *u) {
  int i;
  mv_C(z, u);
  for (i = 0; i < NU; ++i) u[i] += dvec[i];
  mv_Fd(phi, u);
  for (i = 0; i < NLO; ++i) if (u[lo_i[i]] < lo_v[i]) u[lo_i[i]] = lo_v[i];
  for (i = 0; i < NHI; ++i) if (u[hi_i[i]] > hi_v[i]) u[hi_i[i]] = hi_v[i];
}

int PFX_policy(e2eqp_ws *w, const e2eqp_real *obs, e2eqp_real *u, int *iterations) {
  e2eqp_real phi[NPHI];
  int i, st, its = 0;
  for (i = 0; i < NOBS; ++i) {
    if (!(obs[i] - obs[i] == 0)) {  /* NaN or inf */
      for (i = 0; i < NU; ++i) u[i] = ufall[i];
      if (iterations) *iterations = 0;
      return 3;
    }
  }
  for (i = 0; i < NPHI; ++i) {
    e2eqp_real v = obs[feat_idx[i]];
    phi[i] = feat_kind[i] == 1 ? SIN(v) : (feat_kind[i] == 2 ? COS(v) : v);
  }
  for (i = 0; i < NZ; ++i) w->z[i] = zc0[i];
  mv_Zphi(phi, w->z);
#if NM
  for (i = 0; i < NM; ++i) w->h[i] = h0[i];
  mv_Fh(phi, w->h);
#endif
  st = qp_solve(w, &its);
  if (st != 0) for (i = 0; i < NU; ++i) u[i] = ufall[i];
  else readout(w->z, phi, u);
  if (iterations) *iterations = its;
  return st;
}

unsigned long PFX_workspace_size(void) { return (unsigned long)sizeof(PFX_workspace); }
"""


HARNESS = r"""/* harness.c: u for every observation of a binary file (float64, N × n_obs), timing each call.
 * usage: harness OBS_FILE N OUT_U_FILE OUT_TIMES_FILE   (writes float64 u, float64 ns, int32 status) */
#define _POSIX_C_SOURCE 199309L
#include <stdio.h>
#include <stdlib.h>
#include <time.h>
#include "PFX_policy.h"

static double now_ns(void) {
  struct timespec t;
  clock_gettime(CLOCK_MONOTONIC, &t);
  return (double)t.tv_sec * 1e9 + (double)t.tv_nsec;
}

int main(int argc, char **argv) {
  static double obs_d[PFXU_N_OBS], u_d[PFXU_NU];
  static PFX_real obs[PFXU_N_OBS], u[PFXU_NU];
  static PFX_workspace ws;
  FILE *fi, *fu, *ft;
  long n, k;
  int i, its, st;
  if (argc != 5) { fprintf(stderr, "usage: harness OBS N OUT_U OUT_TIMES\n"); return 2; }
  n = atol(argv[2]);
  fi = fopen(argv[1], "rb"); fu = fopen(argv[3], "wb"); ft = fopen(argv[4], "wb");
  if (!fi || !fu || !ft) { fprintf(stderr, "cannot open files\n"); return 2; }
  for (k = 0; k < n; ++k) {
    double t0, t1;
    int32_t st32;
    if (fread(obs_d, sizeof(double), PFXU_N_OBS, fi) != PFXU_N_OBS) { fprintf(stderr, "short read\n"); return 2; }
    for (i = 0; i < PFXU_N_OBS; ++i) obs[i] = (PFX_real)obs_d[i];
    t0 = now_ns();
    st = PFX_policy(&ws, obs, u, &its);
    t1 = now_ns();
    for (i = 0; i < PFXU_NU; ++i) u_d[i] = (double)u[i];
    fwrite(u_d, sizeof(double), PFXU_NU, fu);
    t1 -= t0;
    fwrite(&t1, sizeof(double), 1, ft);
    st32 = st;
    fwrite(&st32, sizeof(int32_t), 1, ft);
  }
  fclose(fi); fclose(fu); fclose(ft);
  return 0;
}
"""


def harness_source(prefix: str = "e2eqp") -> str:
    return HARNESS.replace("PFXU", prefix.upper()).replace("PFX", prefix).replace(
        "#include <time.h>", "#include <time.h>\n#include <stdint.h>")

"""`--to c`: a self-contained C99 library (one header, one source, libm only, no heap) that
computes u from the observation, with the run's estimator (measurement in, input out).

The QP solver is a dense dual active-set method (Goldfarb–Idnani) specialized at export time
to the problem's sizes and fixed matrices: H = L Lᵀ is factored here, J₀ = L⁻ᵀ and H⁻¹ are
constants in the source; per call it starts from the unconstrained minimizer z = −H⁻¹q, adds the
equalities, then repeatedly the most violated inequality, keeping Jᵀ N_A = [R; 0] up to date with
Givens rotations (O(n²) per added or dropped constraint, no factorization at run time). A fixed
number of iterations bounds the work; every call returns a status. Constant sparse matrices
(bound rows of G, selections) are stored as CSR, dense ones dense.

The same source builds in float64 (default) or float32 (`-DE2EQP_FLOAT32`).
"""

from __future__ import annotations

import math

import numpy as np

from e2eqp_cli.errors import SpecError

SOLVED, MAX_ITER, INFEASIBLE, BAD_INPUT = 0, 1, 2, 3


def _lit(v: float) -> str:
    return repr(float(v)) if float(v) != int(v) or abs(v) >= 1e15 else f"{float(v):.1f}"


def _arr(name: str, v, ctype: str = "e2eqp_real") -> str:
    v = np.asarray(v).reshape(-1)
    if v.size == 0:
        return f"static const {ctype} {name}[1] = {{0}};\n"
    if ctype == "int":
        body = ", ".join(str(int(x)) for x in v)
    else:
        body = ", ".join(_lit(x) for x in v)
    lines, line = [], ""
    for tok in body.split(", "):
        if len(line) + len(tok) > 110:
            lines.append(line)
            line = ""
        line += tok + ", "
    lines.append(line)
    return f"static const {ctype} {name}[{v.size}] = {{\n  " + "\n  ".join(lines).rstrip(", ") + "\n};\n"


def _matvec(fname: str, A: np.ndarray, accumulate: bool) -> str:
    """`static void fname(const e2eqp_real *x, e2eqp_real *y)`: y (+)= A x, dense or CSR."""
    A = np.asarray(A, float)
    r, c = A.shape
    nnz = int(np.count_nonzero(A))
    op = "+=" if accumulate else "="
    if r == 0:
        return f"static void {fname}(const e2eqp_real *x, e2eqp_real *y) {{ (void)x; (void)y; }}\n"
    if nnz > 0.5 * r * c:
        return (_arr(f"{fname}_A", A)
                + f"static void {fname}(const e2eqp_real *x, e2eqp_real *y) {{\n"
                f"  int i, j;\n  for (i = 0; i < {r}; ++i) {{\n    e2eqp_real s = 0;\n"
                f"    for (j = 0; j < {c}; ++j) s += {fname}_A[i * {c} + j] * x[j];\n"
                f"    y[i] {op} s;\n  }}\n}}\n")
    ptr, col, val = [0], [], []
    for i in range(r):
        nz = np.nonzero(A[i])[0]
        col += nz.tolist()
        val += A[i, nz].tolist()
        ptr.append(len(col))
    return (_arr(f"{fname}_p", ptr, "int") + _arr(f"{fname}_c", col, "int") + _arr(f"{fname}_v", val)
            + f"static void {fname}(const e2eqp_real *x, e2eqp_real *y) {{\n"
            f"  int i, k;\n  for (i = 0; i < {r}; ++i) {{\n    e2eqp_real s = 0;\n"
            f"    for (k = {fname}_p[i]; k < {fname}_p[i + 1]; ++k) s += {fname}_v[k] * x[{fname}_c[k]];\n"
            f"    y[i] {op} s;\n  }}\n}}\n"
            )


def _csr_rows(name: str, A: np.ndarray) -> str:
    """CSR arrays of the constraint rows (the solver reads single rows)."""
    ptr, col, val = [0], [], []
    for i in range(A.shape[0]):
        nz = np.nonzero(A[i])[0]
        col += nz.tolist()
        val += A[i, nz].tolist()
        ptr.append(len(col))
    return _arr(f"{name}_p", ptr, "int") + _arr(f"{name}_c", col, "int") + _arr(f"{name}_v", val)


def generate(export: dict, prefix: str = "e2eqp", max_iter: int | None = None) -> tuple[str, str]:
    """(header text, source text) of the C library for an extracted policy."""
    meta, a = export["meta"], export["arrays"]
    if not prefix.isidentifier():
        raise SpecError(f"export --name: `{prefix}` must be a C identifier (letters, digits, _)")
    H = a["H"]
    n = H.shape[0]
    try:
        Lc = np.linalg.cholesky(H)
    except np.linalg.LinAlgError:
        raise SpecError(
            "export --to c: the QP's H is not positive definite; the generated dual active-set solver needs a "
            "positive-definite H (json/npz export the data all the same)"
        ) from None
    J0 = np.linalg.solve(Lc, np.eye(n)).T  # H⁻¹ = J₀ J₀ᵀ
    G, E = a.get("G"), a.get("E")
    m = 0 if G is None else G.shape[0]
    p = 0 if E is None else E.shape[0]
    nphi = meta["sizes"]["n_phi"]
    # the start of every solve, folded into the maps: the equality-constrained minimizer
    # z_E = Kq q + Kb b (z = −H⁻¹q without equalities) = zc0 + Zφ φ, and the factor with the
    # equalities already active, J_E = J₀ Q with J₀ᵀEᵀ = Q [R_E; 0] (then J_Eᵀ Eᵀ = [R_E; 0]).
    if p:
        if p > n:
            raise SpecError(f"export --to c: {p} equality constraints on {n} variables")
        Q, RE = np.linalg.qr(J0.T @ E.T, mode="complete")
        dg = np.abs(np.diag(RE[:p]))
        if dg.min() <= 1e-12 * max(1.0, dg.max()):
            raise SpecError("export --to c: the equality constraints E are linearly dependent; the solver needs full row rank")
        JE = J0 @ Q
        J1, J2 = JE[:, :p], JE[:, p:]
        Kq = -J2 @ J2.T
        Kb = J1 @ np.linalg.inv(RE[:p]).T
        zc0 = Kq @ a["q0"] + Kb @ a["b0"]
        Zphi = Kq @ a["Fq"] + Kb @ a["Fb"]
        R0 = RE[:p]
    else:
        JE = J0
        Hinv = J0 @ J0.T
        zc0 = -Hinv @ a["q0"]
        Zphi = -Hinv @ a["Fq"]
        R0 = np.zeros((0, 0))
    sz = meta["sizes"]
    n_obs, nphi, nu = sz["n_obs"], sz["n_phi"], sz["nu"]
    est = meta["estimator"]
    n_meas = est["n_meas"]
    max_iter = int(max_iter or 4 * (n + m + p) + 10)
    P = prefix
    U = prefix.upper()

    hdr = f"""/* {P}_policy.h: the exported e2eqp policy `{meta['spec']['name']}` ({meta['structure']}), format {meta['format']} v{meta['version']}.
 * Generated by `e2eqp export --to c`; C99, libm only, no heap. Build in float32 with -D{U}_FLOAT32
 * (or E2EQP_FLOAT32). Reentrant: every call takes the caller's {P}_workspace (the estimator's state
 * and the solver's scratch; no static data is written), so controllers and threads do not interfere.
 *
 *   {P}_policy(ws, obs, u, iters)  u from the policy's observation ({n_obs} values: {', '.join(meta['names']['observation'][:6])}{', ...' if n_obs > 6 else ''})
 *   {P}_init(ws, meas0)       start the estimator ({est['kind']}) from the first measurement
 *   {P}_step(ws, meas, u)     u_t from the measurement at t, then the estimator update
 * ws: a {P}_workspace the caller owns (static, on the stack, or in a struct), one per controller.
 * The measurement ({n_meas} values) is {'the plant state' if est['kind'] == 'none' else "the plant output y"}; inputs: {', '.join(meta['names']['input'])}.
 * Return value: {U}_SOLVED (0), {U}_MAX_ITER (1), {U}_INFEASIBLE (2), {U}_BAD_INPUT (3, a non-finite
 * value); on any status but 0, u is the fallback input (the training rollout's: the readout of z = 0).
 */
#ifndef {U}_POLICY_H
#define {U}_POLICY_H

#if defined({U}_FLOAT32) || defined(E2EQP_FLOAT32)
typedef float {P}_real;
#else
typedef double {P}_real;
#endif

#define {U}_N_OBS {n_obs}
#define {U}_N_MEAS {n_meas}
#define {U}_NU {nu}
#define {U}_NZ {n}
#define {U}_M {m}
#define {U}_P {p}
#define {U}_MAX_ITERATIONS {max_iter}
enum {{ {U}_SOLVED = 0, {U}_MAX_ITER = 1, {U}_INFEASIBLE = 2, {U}_BAD_INPUT = 3 }};

typedef struct {{
  {P}_real obs[{max(1, n_obs)}];   /* the observation the estimator holds (ξ, or the history) */
  int started;
  /* the QP solver's scratch, rewritten by every call */
  {P}_real z[{n}], J[{max(1, n * n if m else 1)}], R[{max(1, n * n if m else 1)}];
  {P}_real d[{n}], dz[{n}], r[{n}], mu[{n}], h[{max(1, m)}];
  unsigned char on[{max(1, m)}];
  int act[{n}], nact;
}} {P}_workspace;

int {P}_policy({P}_workspace *ws, const {P}_real *obs, {P}_real *u, int *iterations);
void {P}_init({P}_workspace *ws, const {P}_real *meas0);
int {P}_step({P}_workspace *ws, const {P}_real *meas, {P}_real *u);
unsigned long {P}_workspace_size(void);

#endif
"""
    src = [f'/* {P}_policy.c: generated by `e2eqp export --to c` (see {P}_policy.h). */\n#include <math.h>\n#include "{P}_policy.h"\n',
           ("" if P == "e2eqp" else f"typedef {P}_real e2eqp_real;\n") + f"typedef {P}_workspace e2eqp_ws;\n" + f"#define NZ {n}\n#define NM {m}\n#define NP {p}\n#define NPHI {nphi}\n#define NOBS {n_obs}\n#define NU {nu}\n",
           f"#define E2EQP_MAXIT {U}_MAX_ITERATIONS\n",
           f"#if defined({U}_FLOAT32) || defined(E2EQP_FLOAT32)\n#define TOL 1e-5f\n#define DEP 1e-6f\n#define SIN sinf\n#define COS cosf\n#define SQRT sqrtf\n"
           f"#else\n#define TOL 1e-12\n#define DEP 1e-13\n#define SIN sin\n#define COS cos\n#define SQRT sqrt\n#endif\n"]
    # constants
    # separable (diagonal H, every inequality a bound on one variable, no equality): a clamp
    sep = bool(m) and not p and np.count_nonzero(H - np.diag(np.diag(H))) == 0 and bool(
        (np.count_nonzero(G, axis=1) == 1).all())
    src.append(f"#define SEPARABLE {int(sep)}\n")
    if m and not sep:
        src.append(_arr("J0", JE.T))  # column-major: J0[j*NZ + i] = J_E[i][j]
        # R_E (the equalities' block), packed by columns
        src.append(_arr("R0", [R0[i, j] for j in range(p) for i in range(j + 1)]))
    kinds = {"id": 0, "sin": 1, "cos": 2}
    src.append(_arr("feat_kind", [kinds[k] for k in meta["features"]["kind"]], "int"))
    src.append(_arr("feat_idx", meta["features"]["index"], "int"))
    src.append(_arr("zc0", zc0))
    src.append(_matvec("mv_Zphi", Zphi, True))
    if m:
        src.append(_csr_rows("G", G))
        src.append(_arr("h0", a["h0"]))
        src.append(_matvec("mv_Fh", a["Fh"], True))
        src.append(_arr("hscale", 1.0 + np.abs(a["h0"])))
    src.append(_matvec("mv_C", a["C"], False))
    src.append(_arr("dvec", a["d"]))
    src.append(_arr("ufall", a["u_fallback"]))
    src.append(_matvec("mv_Fd", a["Fd"] if "Fd" in a else np.zeros((nu, nphi)), True))
    lo, hi = a["lo"], a["hi"]
    ilo = [i for i in range(nu) if math.isfinite(lo[i])]
    ihi = [i for i in range(nu) if math.isfinite(hi[i])]
    src.append(f"#define NLO {len(ilo)}\n#define NHI {len(ihi)}\n")
    src.append(_arr("lo_i", ilo, "int") + _arr("lo_v", lo[ilo]) + _arr("hi_i", ihi, "int") + _arr("hi_v", hi[ihi]))
    src.append(_SOLVER)
    src.append(_READOUT.replace("PFX", P))
    src.append(_estimator(est, a, P, n_obs))
    return hdr, "".join(src)


_SOLVER = r"""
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

_READOUT = r"""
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


def _estimator(est: dict, a: dict, P: str, n_obs: int) -> str:
    kind = est["kind"]
    out = ["\n/* ---------------------------------------------------------------- estimator: " + kind + " */\n"]
    if kind == "none":
        out.append(f"void {P}_init({P}_workspace *s, const e2eqp_real *meas0) {{ (void)meas0; s->started = 1; }}\n"
                   f"int {P}_step({P}_workspace *s, const e2eqp_real *meas, e2eqp_real *u) {{\n"
                   f"  int it;\n  return {P}_policy(s, meas, u, &it);\n}}\n")
        return "".join(out)
    if kind == "luenberger":
        nxi, ny = est["n_state"], est["n_meas"]
        nu = a["est_B"].shape[1]
        out += [_matvec("est_A", a["est_A"], False), _matvec("est_B", a["est_B"], True),
                _matvec("est_L", a["est_L"], True), _matvec("est_C", a["est_C"], False),
                _matvec("est_K0", a["est_K0"], False), _arr("est_uop", a["est_u_op"]), _arr("est_yop", a["est_y_op"])]
        out.append(f"""void {P}_init({P}_workspace *s, const e2eqp_real *meas0) {{
  e2eqp_real dy[{ny}];
  int i;
  for (i = 0; i < {ny}; ++i) dy[i] = meas0[i] - est_yop[i];
  est_K0(dy, s->obs);
  s->started = 1;
}}
int {P}_step({P}_workspace *s, const e2eqp_real *meas, e2eqp_real *u) {{
  e2eqp_real innov[{ny}], du[{nu}], nxt[{nxi}];
  int i, it, st = {P}_policy(s, s->obs, u, &it);
  est_C(s->obs, innov);
  for (i = 0; i < {ny}; ++i) innov[i] = meas[i] - est_yop[i] - innov[i];
  for (i = 0; i < {nu}; ++i) du[i] = u[i] - est_uop[i];
  est_A(s->obs, nxt);
  est_B(du, nxt);
  est_L(innov, nxt);
  for (i = 0; i < {nxi}; ++i) s->obs[i] = nxt[i];
  return st;
}}
""")
        return "".join(out)
    T, nu, ny = est["T_ini"], est["nu"], est["ny"]
    out.append(_arr("est_uinit", a["est_u_init"]))
    out.append(f"""void {P}_init({P}_workspace *s, const e2eqp_real *meas0) {{
  int k, i;
  for (k = 0; k < {T}; ++k) {{
    for (i = 0; i < {nu}; ++i) s->obs[k * {nu} + i] = est_uinit[i];
    for (i = 0; i < {ny}; ++i) s->obs[{T * nu} + k * {ny} + i] = meas0[i];
  }}
  s->started = 1;
}}
int {P}_step({P}_workspace *s, const e2eqp_real *meas, e2eqp_real *u) {{
  int i, it, st;
  for (i = 0; i < {(T - 1) * ny}; ++i) s->obs[{T * nu} + i] = s->obs[{T * nu} + {ny} + i];
  for (i = 0; i < {ny}; ++i) s->obs[{T * nu} + {(T - 1) * ny} + i] = meas[i];
  st = {P}_policy(s, s->obs, u, &it);
  for (i = 0; i < {(T - 1) * nu}; ++i) s->obs[i] = s->obs[{nu} + i];
  for (i = 0; i < {nu}; ++i) s->obs[{(T - 1) * nu} + i] = u[i];
  return st;
}}
""")
    return "".join(out)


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

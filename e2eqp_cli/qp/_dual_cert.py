"""The infeasibility certificate of the compiled dual method (`_dual_kernel`), checked in the kernel.

Goldfarb–Idnani stops on a violated row p whose normal depends on the active rows (c_p = Σ_a r_a c_a
+ e, e the part of c_p outside their span, numerically zero) and that no active inequality can leave
for (r_a ≤ 0 on every inequality row). Then y_p = 1, y_i = −r_a (i = act_a) is a Farkas certificate:
for every w that satisfies the member's rows, c_aᵀw ≤ h_a with r_a ≤ 0 gives r_a c_aᵀw ≥ r_a h_a, so

    h_p ≥ c_pᵀw = Σ_a r_a c_aᵀw + eᵀw ≥ Σ_a r_a h_a + eᵀw,  i.e.  eᵀw ≤ −cert,  cert = Σ_a r_a h_a − h_p,

and a feasible w, if any, has ‖w‖ ≥ cert / ‖e‖. `_farkas` recomputes e and cert from the rows
themselves (not from the factorization's d = Qᵀc_p, so an inaccurate r of a nearly dependent set
still gives a valid bound), adds the rounding those sums and the rows can hide, and accepts the
certificate only when

- every inequality coefficient r_a is ≤ 0 (rechecked),
- cert exceeds 10·tol·(1 + Σ|r_a|)(1 + the member's scale: max |h| and max |Gz| at the iterate,
  over every row) and the slack of `_dual_kernel._implied`: an infeasibility that a solver verifying
  at tol could not call solved (a point violating each row by less than tol, relative to that scale,
  passes the residual check of `solver.residuals`; such a member is handed over as before),
- no feasible point lies within 1e6·(1/σ_min(T) + κ(T)(‖y‖ + ‖w₀‖)) of the origin in w (cert ≥ that
  radius · ‖e‖), y the iterate and w₀ the unconstrained minimizer, κ(T) = σ_max/σ_min of the map
  z = P b + T w (T = L⁻ᵀQ₂, H = LLᵀ): since ‖z − P b‖ ≥ σ_min(T)‖w‖, no feasible z lies within
  about 1e6·(1 + ‖T y‖ + ‖T w₀‖) of P b, i.e. 1e6 times the z-scale of the iterate. Rows that only
  nearly depend on each other and meet far away are a feasible problem, not an infeasible one, and
  are handed over. (A first version took the radius 1e6·(1 + ‖y‖ + ‖w₀‖) in w alone: for an
  ill-conditioned H, w = Q₂ᵀLᵀ(z − P b) stretches the stiff direction by √λ_max(H), and a review
  found members with cond(H) ≥ 1e5 certified that had a feasible z at ‖z‖∞ = 25 … 7700; the torch
  path called those infeasible too.)

A member the certificate convinces is PRIMAL_INFEASIBLE at once (its z the iterate, no gradient), with
no torch-path run; any other stop of the kind is handed to the torch path, which decides.
"""

from __future__ import annotations

import math

from e2eqp_cli.qp._kernel import member  # inlined where called (no call, no reference counting)


@member
def _farkas(Ct, cn, rr, act, k, m, p, hh, thr, y, w0, e, eps, slack, tol, stretch):
    """Whether y_p = 1, y_act[a] = −rr[a] (a < k) certifies that the member's rows (Ct, h' = hh) have
    no common point (module docstring). stretch: (1/σ_min(T), σ_max(T)/σ_min(T)) of the factor's
    z = P b + T w. e: workspace (r)."""
    r = Ct.shape[1]
    cert, scale, rsum = -hh[p], abs(hh[p]), 0.0
    hmax = abs(hh[p])
    sc = cn[p]  # the scale of the combination Σ |y_i| |c_i|, for the rounding of e
    for j in range(r):
        e[j] = Ct[p, j]
    for a in range(k):
        i = act[a]
        ra = rr[a]
        if i < m and ra > 0.0:
            return False
        v = ra * hh[i]
        cert += v
        scale += abs(v)
        rsum += abs(ra)
        hmax = max(hmax, abs(hh[i]))
        sc += abs(ra) * cn[i]
        for j in range(r):
            e[j] -= ra * Ct[i, j]
    en, yn, wn = 0.0, 0.0, 0.0
    for j in range(r):
        en += e[j] * e[j]
        yn += y[j] * y[j]
        wn += w0[j] * w0[j]
    # the rounding the sums for e can hide (k + 1 terms in each of r entries), and that of the rows
    # themselves (C = G T, formed once: at most ~1e3 eps of their norms), carried by |y|
    enorm = math.sqrt(en) + (2.0 * (k + 1) * math.sqrt(r) + 1e3) * eps * sc
    # the member's scale as the residuals measure it (max |h|, max |Gz| over every row): |h_i| and
    # |(G P b)_i| are within thr_i / (100 eps) (`_dual_batch`), |c_iᵀy| is Gz's part at the iterate
    big = hmax
    for i in range(m):
        v = 0.0
        for j in range(r):
            v += Ct[i, j] * y[j]
        big = max(big, thr[i] / (100.0 * eps) + abs(v))
    if not (cert > slack * (1.0 + scale) and cert > 10.0 * tol * (1.0 + rsum) * (1.0 + big)):
        return False
    return enorm * 1e6 * (stretch[0] + stretch[1] * (math.sqrt(yn) + math.sqrt(wn))) <= cert

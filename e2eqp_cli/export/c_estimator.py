"""C99 text of the exported policy's estimator for `export --to c`: `PFX_init` and `PFX_step` for
no estimator (the measurement is the observation), a Luenberger observer, or a DeePC history."""

from __future__ import annotations

from e2eqp_cli.export.c_emit import arr, matvec


def estimator(est: dict, a: dict, P: str, n_obs: int) -> str:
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
        out += [matvec("est_A", a["est_A"], False), matvec("est_B", a["est_B"], True),
                matvec("est_L", a["est_L"], True), matvec("est_C", a["est_C"], False),
                matvec("est_K0", a["est_K0"], False), arr("est_uop", a["est_u_op"]), arr("est_yop", a["est_y_op"])]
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
    out.append(arr("est_uinit", a["est_u_init"]))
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

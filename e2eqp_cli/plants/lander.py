"""Planar lunar lander with a fuel-slosh pendulum, after the rocket-with-slosh model of Howell,
Fu & Manchester, "Direct Policy Optimization using Deterministic Sampling and Collocation"
(ICRA 2021), with a gimballed engine and a damped slosh hinge.

Coordinates (world frame: y horizontal, z up; angles in rad):
    y, z  position of the rigid body's centre of mass (CoM), m;
    φ     pitch: tilt of the body axis b = (sin φ, cos φ) from the vertical, positive toward +y;
    ψ     slosh angle: ABSOLUTE angle of the fuel pendulum from the downward vertical, in the
          same sense as φ (ψ = φ: the pendulum lies along the body axis; ψ = 0 at hover).
State x = [y, z, φ, ψ, ẏ, ż, φ̇, ψ̇] (nx = 8). Input u = [F, δ]: thrust magnitude F (N) and
gimbal angle δ (rad); the thrust acts at the gimbal point r_c − l₁ b along the body axis turned
by δ, i.e. along (sin(φ+δ), cos(φ+δ)). A positive δ therefore pushes the tail toward +y and
pitches the nose toward −y (moment −F l₁ sin δ). Disturbance w = [w_y, w_z] (nw = 2): a world-
frame force (N) on the rigid body's CoM (zero for a nominal rollout). Output y = [y, z, φ, ẏ,
ż, φ̇] (ny = 6): the rigid-body states a navigation system measures; the slosh is unmeasured.

Bodies: rigid body of mass m₁, pitch inertia J about its CoM; fuel point mass m_f on a massless
pendulum of length l₃ hinged l₂ below the CoM on the body axis, so
    r_f = (y − l₂ sin φ − l₃ sin ψ, z − l₂ cos φ − l₃ cos ψ).
Lagrangian L = ½m₁|ṙ_c|² + ½Jφ̇² + ½m_f|ṙ_f|² − g(m₁ z + m_f r_f,z) gives, with m = m₁ + m_f,
q = [y, z, φ, ψ] and M(q) q̈ + h(q, q̇) = Q:
    M = [[m, 0, −m_f l₂ cφ, −m_f l₃ cψ],
         [0, m,  m_f l₂ sφ,  m_f l₃ sψ],
         [·, ·, J + m_f l₂², m_f l₂ l₃ cos(φ−ψ)],
         [·, ·, ·, m_f l₃²]]                                (symmetric),
    h = [m_f (l₂ sφ φ̇² + l₃ sψ ψ̇²),
         m_f (l₂ cφ φ̇² + l₃ cψ ψ̇²) + m g,
         m_f l₂ l₃ sin(φ−ψ) ψ̇² + m_f g l₂ sφ,
         m_f l₂ l₃ sin(ψ−φ) φ̇² + m_f g l₃ sψ],
    Q = [F sin(φ+δ) + w_y, F cos(φ+δ) + w_z, −F l₁ sin δ + c (ψ̇−φ̇), −c (ψ̇−φ̇)].
The hinge damper is a torque −c(ψ̇ − φ̇) on the pendulum (and its reaction on the body), with
    c = 2 ζ m_f l₃² ω_n,   ω_n = √(g / l₃),
the damping of the isolated pendulum at its natural frequency under the nominal thrust
acceleration, which at hover equals g (F/m = g). c follows ζ, m_f and l₃ per rollout. M q̈ = Q − h
is solved in closed form (Schur complement on the (y, z) block, no LAPACK call); RK4 at
``substeps`` sub-steps.

Ground (``ground_contact: true``, the default): the pad is the plane z_c = 0, where z_c is the
altitude of the lowest landing-leg footpad, the legs' contact points sitting ``leg_height`` below
the CoM along the body axis and ``leg_span`` to either side of it:
    z_c(x) = z − h_leg cos φ − s_leg |sin φ|                (`contact_height`).
Touchdown is the first control step whose free-flight end state has z_c ≤ 0: within that step the
positions (y, z, φ, ψ) are interpolated by the cubic Hermite polynomial through both ends (their
rates as slopes; exact for constant accelerations), the velocities linearly, and the touchdown
fraction τ ∈ (0, 1] is the root of z_c along that path (bisection, then one Newton step that carries
the gradient: dτ/dθ = −∂z_c/∂θ / ż_c, the implicit-function derivative of the event). The step
returns the state AT touchdown (z_c = 0, the impact velocities); from the next step on the engine is
cut (contact probes) and the vehicle rests there: positions frozen, velocities zero. So no sample
ever has z_c < 0, and a sample with z_c ≤ 1e-9 m is on the ground. A dip below the pad and back
within one step is not detected (at 0.1 s steps and landing speeds this is a graze of < 1 cm).
`linearize` and the operating points are those of the free-flight dynamics (the hover point, with
the CoM at z = 0, lies 2 m below the standing height: it is a linearization point and the MPC's
aim point, below the pad, so that no descent stalls above it).

Total mass (``fixed_total_mass``): false keeps m₁ = ``dry_mass`` whatever m_f is drawn, so a slosh-
mass dispersion is also a total-mass dispersion the rigid MPC (built at m₁ + m_f nominal) does not
know about; true holds the total m₁ + m_f at its nominal value (a gauged propellant load: what is
uncertain is only how much of it sloshes), m₁ = (dry_mass + slosh_mass nominal) − m_f per rollout.

The MPC's model (`rigid_step`, `rigid_model`) is the rigid body with the fuel lumped at its CoM:
mass m = m₁ + m_f, inertia J, lever arm l₁, no slosh coordinate:
    m ÿ = F sin(φ+δ) + w_y,   m z̈ = F cos(φ+δ) + w_z − m g,   J φ̈ = −F l₁ sin δ.
"""

from __future__ import annotations

import math
from typing import ClassVar

import torch
from pydantic import Field, model_validator

from e2eqp_cli.errors import SpecError
from e2eqp_cli.plants.base import ContinuousParams, ContinuousPlant, ParamValues, Tensor
from e2eqp_cli.plants.lander_rigid import LanderRigidModel, RigidModel  # noqa: F401 - RigidModel re-exported


class LanderParams(ContinuousParams):
    dry_mass: float = Field(1000.0, gt=0, description="rigid-body mass m1 in kg (> 0): structure, engine, payload and non-sloshing propellant; 1000 nominal; randomizable")
    inertia: float = Field(1500.0, gt=0, description="rigid-body pitch inertia J about its CoM in kg·m^2 (> 0), 1500 nominal; randomizable")
    slosh_mass: float = Field(1000.0, gt=0, description="sloshing propellant mass m_f in kg (> 0), 1000 nominal (propellant fraction 0.5 at touchdown); randomizable")
    thrust_arm: float = Field(1.5, gt=0, description="distance l1 from the CoM down the body axis to the engine gimbal in m (> 0), 1.5 nominal; randomizable")
    slosh_hinge: float = Field(0.3, ge=0, description="distance l2 from the CoM down the body axis to the slosh pendulum hinge in m (>= 0), 0.3 nominal; randomizable")
    slosh_length: float = Field(0.5, gt=0, description="slosh pendulum length l3 in m (> 0), 0.5 nominal (natural frequency sqrt(g/l3) = 1.8 rad/s); randomizable")
    slosh_damping_ratio: float = Field(0.05, ge=0, description="damping ratio zeta of the slosh hinge (dimensionless, >= 0), 0.05 nominal (baffled tank); randomizable")
    gravity: float = Field(1.62, ge=0, description="gravitational acceleration g in m/s^2 (>= 0), 1.62 nominal (Moon)")
    thrust_min: float = Field(800.0, gt=0, description="minimum thrust of the lit engine in N (> 0), 800 nominal (about 1/4 of the 3240 N hover thrust)")
    thrust_max: float = Field(8000.0, gt=0, description="maximum thrust in N (> thrust_min), 8000 nominal (thrust-to-weight 2.5)")
    gimbal_max: float = Field(math.radians(10.0), gt=0, lt=math.pi / 2, description="gimbal limit |delta| <= gimbal_max in rad (0 < . < pi/2), 0.1745 (10 deg) nominal")
    dt: float = Field(0.1, gt=0, description="control period in s (> 0), 0.1 nominal")
    ground_contact: bool = Field(True, description="the pad z_c = 0 stops the vehicle: touchdown freezes it (false: free flight through z = 0, as before)")
    leg_height: float = Field(2.0, gt=0, description="footpads' distance below the CoM along the body axis in m (> 0), 2.0 nominal (the CoM altitude when standing upright)")
    leg_span: float = Field(1.5, ge=0, description="footpads' distance to either side of the body axis in m (>= 0), 1.5 nominal: a tilted vehicle touches with its lower foot")
    fixed_total_mass: bool = Field(False, description="true: m1 = (dry_mass + slosh_mass) - m_f per rollout, the total mass stays nominal when slosh_mass is randomized; false: m1 = dry_mass")

    @model_validator(mode="after")
    def _consistent(self):
        if self.thrust_min >= self.thrust_max:
            raise ValueError(f"thrust_min = {self.thrust_min} N must be below thrust_max = {self.thrust_max} N")
        weight = (self.dry_mass + self.slosh_mass) * self.gravity
        if self.gravity > 0 and not (self.thrust_min <= weight <= self.thrust_max):
            raise ValueError(
                f"the hover thrust (dry_mass + slosh_mass)·gravity = {weight:.6g} N must lie within "
                f"[thrust_min, thrust_max] = [{self.thrust_min:.6g}, {self.thrust_max:.6g}] N"
            )
        return self


class Lander(ContinuousPlant, LanderRigidModel):
    """Planar lander (y, z, φ) with a damped fuel-slosh pendulum ψ; inputs thrust F and gimbal δ."""

    name = "lander"
    Params = LanderParams
    state_names = ("y", "z", "phi", "psi", "y_dot", "z_dot", "phi_dot", "psi_dot")
    input_names = ("thrust", "gimbal")
    disturbance_names = ("force_y", "force_z")
    units: ClassVar[dict[str, str]] = {
        "y": "m", "z": "m", "phi": "rad", "psi": "rad", "y_dot": "m/s", "z_dot": "m/s", "phi_dot": "rad/s",
        "psi_dot": "rad/s", "thrust": "N", "gimbal": "rad", "force_y": "N", "force_z": "N",
    }
    output_names = ("y", "z", "phi", "y_dot", "z_dot", "phi_dot")
    rigid_state_names: ClassVar[tuple[str, ...]] = ("y", "z", "phi", "y_dot", "z_dot", "phi_dot")
    randomizable: ClassVar[tuple[str, ...]] = (
        "dry_mass",
        "inertia",
        "slosh_mass",
        "thrust_arm",
        "slosh_hinge",
        "slosh_length",
        "slosh_damping_ratio",
    )
    _RIGID = (0, 1, 2, 4, 5, 6)  # indices of the rigid-body states in x

    _ON_GROUND = 1e-9  # m: a sample with z_c at or below this rests on the pad

    def _masses(self, P: ParamValues) -> tuple[Tensor, Tensor]:
        """(m₁, m_f) per batch member; with `fixed_total_mass` m₁ = m_total nominal − m_f."""
        mf = P["slosh_mass"]
        if not self.params.fixed_total_mass:
            return P["dry_mass"], mf
        total = self.params.dry_mass + self.params.slosh_mass
        m1 = total - mf
        if bool((m1 <= 0).any()):
            raise SpecError(
                f"plant lander: fixed_total_mass keeps m1 + m_f = {total:g} kg, so slosh_mass must stay below "
                f"{total:g} kg; got up to {float(mf.max()):g} kg"
            )
        return m1, mf

    def _resolve(self, p, x):
        if self.params.fixed_total_mass and p and "dry_mass" in p:
            raise SpecError(
                "plant lander: `dry_mass` cannot be randomized with fixed_total_mass: true (the dry mass is then "
                "the nominal total minus the drawn slosh_mass); randomize slosh_mass, or set fixed_total_mass: false"
            )
        return super()._resolve(p, x)

    def hinge_damping(self, P: ParamValues) -> Tensor:
        """c = 2 ζ m_f l₃² √(g / l₃) in N·m·s/rad, per batch member."""
        l3 = P["slosh_length"]
        return 2.0 * P["slosh_damping_ratio"] * P["slosh_mass"] * l3**2 * torch.sqrt(self.params.gravity / l3)

    def _xdot(self, x: Tensor, u: Tensor, w: Tensor, P: ParamValues) -> Tensor:
        g = self.params.gravity
        (m1, mf), J = self._masses(P), P["inertia"]
        l1, l2, l3 = P["thrust_arm"], P["slosh_hinge"], P["slosh_length"]
        m = m1 + mf
        phi, psi = x[:, 2], x[:, 3]
        vel = x[:, 4:]
        phid, psid = x[:, 6], x[:, 7]
        F, delta = u[:, 0], u[:, 1]
        sphi, cphi, spsi, cpsi = torch.sin(phi), torch.cos(phi), torch.sin(psi), torch.cos(psi)
        s_rel, c_rel = torch.sin(phi - psi), torch.cos(phi - psi)
        b = (
            F * torch.sin(phi + delta) + w[:, 0] - mf * (l2 * sphi * phid**2 + l3 * spsi * psid**2),
            F * torch.cos(phi + delta) + w[:, 1] - mf * (l2 * cphi * phid**2 + l3 * cpsi * psid**2) - m * g,
            -F * l1 * torch.sin(delta) - mf * l2 * l3 * s_rel * psid**2 - mf * g * l2 * sphi,
            mf * l2 * l3 * s_rel * phid**2 - mf * g * l3 * spsi,
        )  # Q − h without the damper
        damper = self.hinge_damping(P) * (psid - phid)
        b3, b4 = b[2] + damper, b[3] - damper
        # M = [[m I, C], [Cᵀ, D]]: eliminate (y, z); the Schur complement D − CᵀC/m is
        # [[J + μ l₂², μ l₂ l₃ cos(φ−ψ)], [·, μ l₃²]] with the reduced mass μ = m₁ m_f / m.
        c13, c14, c23, c24 = -mf * l2 * cphi, -mf * l3 * cpsi, mf * l2 * sphi, mf * l3 * spsi
        mu = m1 * mf / m
        s11, s12, s22 = J + mu * l2**2, mu * l2 * l3 * c_rel, mu * l3**2
        e1 = b3 - (c13 * b[0] + c23 * b[1]) / m
        e2 = b4 - (c14 * b[0] + c24 * b[1]) / m
        det = mu * l3**2 * (J + mu * l2**2 * s_rel**2)  # = s11 s22 − s12², > 0
        phidd = (s22 * e1 - s12 * e2) / det
        psidd = (s11 * e2 - s12 * e1) / det
        ydd = (b[0] - c13 * phidd - c14 * psidd) / m
        zdd = (b[1] - c23 * phidd - c24 * psidd) / m
        qdd = torch.stack((ydd, zdd, phidd, psidd), dim=1)
        return torch.cat((vel, qdd), dim=1)

    def output(self, x: Tensor) -> Tensor:
        self._check_x(x)
        return x[:, self._RIGID]

    # ------------------------------------------------------------ ground contact
    def contact_height(self, x: Tensor) -> Tensor:
        """Altitude of the lowest footpad z_c = z − h_leg cos φ − s_leg |sin φ| in m: x (..., 8) -> (...)."""
        P = self.params
        phi = x[..., 2]
        return x[..., 1] - P.leg_height * torch.cos(phi) - P.leg_span * torch.sin(phi).abs()

    def _path_slope(self, x0: Tensor, x1: Tensor, tau: Tensor) -> Tensor:
        """dz_c/dτ along the Hermite path of `_hermite` at τ (M,)."""
        t, dt = tau[:, None], self.dt
        d00, d10, d01, d11 = 6 * t**2 - 6 * t, 3 * t**2 - 4 * t + 1, -6 * t**2 + 6 * t, 3 * t**2 - 2 * t
        dq = d00 * x0[:, 1:3] + d10 * dt * x0[:, 5:7] + d01 * x1[:, 1:3] + d11 * dt * x1[:, 5:7]  # d(z, φ)/dτ
        phi = self._hermite(x0, x1, tau)[:, 2]
        P = self.params
        return dq[:, 0] + (P.leg_height * torch.sin(phi) - P.leg_span * torch.sign(torch.sin(phi)) * torch.cos(phi)) * dq[:, 1]

    def on_ground(self, x: Tensor) -> Tensor:
        """(...,) bool: the sample rests on (or touches) the pad."""
        return self.contact_height(x) <= self._ON_GROUND

    def free_step(self, x: Tensor, u: Tensor, w: Tensor | None = None, p=None) -> Tensor:
        """One control period of free flight (no ground): x (M, 8) -> (M, 8)."""
        x, u, w = self._check_xuw(x, u, w)
        return super()._step(x, u, w, self._resolve(p, x))

    def _hermite(self, x0: Tensor, x1: Tensor, tau: Tensor) -> Tensor:
        """State at fraction τ (M,) of the step from x0 to x1 (M, 8): positions by the cubic Hermite
        polynomial (rates as slopes), velocities linearly."""
        t = tau[:, None]
        h00, h10, h01, h11 = 2 * t**3 - 3 * t**2 + 1, t**3 - 2 * t**2 + t, -2 * t**3 + 3 * t**2, t**3 - t**2
        dt = self.dt
        q = h00 * x0[:, :4] + h10 * dt * x0[:, 4:] + h01 * x1[:, :4] + h11 * dt * x1[:, 4:]
        v = x0[:, 4:] + t * (x1[:, 4:] - x0[:, 4:])
        return torch.cat((q, v), dim=1)

    def touchdown_fraction(self, x0: Tensor, x1: Tensor) -> Tensor:
        """τ (M,) in (0, 1]: where z_c crosses 0 on the interpolated path from x0 (z_c > 0) to the
        free-flight end x1 (z_c ≤ 0). Bisection (no graph) brackets the root to 1e-13; one Newton
        step from there carries the event's implicit derivative."""
        with torch.no_grad():
            a = torch.zeros(x0.shape[0], dtype=x0.dtype, device=x0.device)
            b = torch.ones_like(a)
            x0d, x1d = x0.detach(), x1.detach()
            for _ in range(45):
                mid = 0.5 * (a + b)
                below = self.contact_height(self._hermite(x0d, x1d, mid)) <= 0
                a, b = torch.where(below, a, mid), torch.where(below, mid, b)
            tau_b = b
        xb = self._hermite(x0, x1, tau_b)
        slope_d = self._path_slope(x0.detach(), x1.detach(), tau_b)  # < 0 at a descending crossing
        safe = torch.where(slope_d < 0, slope_d, torch.full_like(slope_d, -1.0))
        return tau_b - (self.contact_height(xb) - self.contact_height(xb).detach()) / safe

    def _touchdown_state(self, x0: Tensor, x1: Tensor, tau: Tensor) -> Tensor:
        xt = self._hermite(x0, x1, tau)
        # the foot on the pad (the interpolated z_c is 0 to the root's tolerance, ~1e-13 m): z = h_leg cos φ
        # + s_leg |sin φ| (the event's exact dependence of z on φ) plus 1e-12 m, so that roundoff never
        # puts z_c below 0
        z = xt[:, 1] - self.contact_height(xt) + 1e-12
        return torch.cat((xt[:, :1], z[:, None], xt[:, 2:]), dim=1)

    def _step(self, x: Tensor, u: Tensor, w: Tensor, P: ParamValues) -> Tensor:
        x1 = super()._step(x, u, w, P)
        if not self.params.ground_contact:
            return x1
        resting = self.on_ground(x)
        crossing = ~resting & (self.contact_height(x1) <= 0)
        out = x1
        if bool(crossing.any()):
            idx = crossing.nonzero().squeeze(1)
            xt = self._touchdown_state(x[idx], x1[idx], self.touchdown_fraction(x[idx], x1[idx]))
            out = out.index_put((idx,), xt)
        if bool(resting.any()):
            rest = torch.cat((x[:, :4], torch.zeros_like(x[:, 4:])), dim=1)
            out = torch.where(resting[:, None], rest, out)
        return out

    def linearize(self, x0: Tensor, u0: Tensor, p=None):
        """Jacobians of the free-flight step (the ground is an event, not part of the linearization)."""
        if not self.params.ground_contact:
            return super().linearize(x0, u0, p)
        return Lander(self.params.model_copy(update={"ground_contact": False})).linearize(x0, u0, p)

    def energy(self, x: Tensor, p=None) -> Tensor:
        """Kinetic plus gravitational energy in J (zero potential at z = 0)."""
        self._check_x(x)
        P = self._resolve(p, x)
        g = self.params.gravity
        (m1, mf), J = self._masses(P), P["inertia"]
        l2, l3 = P["slosh_hinge"], P["slosh_length"]
        z, phi, psi, yd, zd, phid, psid = x[:, 1], x[:, 2], x[:, 3], x[:, 4], x[:, 5], x[:, 6], x[:, 7]
        vfy = yd - l2 * torch.cos(phi) * phid - l3 * torch.cos(psi) * psid
        vfz = zd + l2 * torch.sin(phi) * phid + l3 * torch.sin(psi) * psid
        T = 0.5 * m1 * (yd**2 + zd**2) + 0.5 * J * phid**2 + 0.5 * mf * (vfy**2 + vfz**2)
        V = g * (m1 * z + mf * (z - l2 * torch.cos(phi) - l3 * torch.cos(psi)))
        return T + V

    def pose(self, x: Tensor) -> Tensor:
        """Foxglove pose per step: x (T, 8) -> (T, 7) = [px, py, pz, qx, qy, qz, qw].

        The plane of motion is the world x–z plane: world x = y, world y = 0, world z = z
        (altitude); the body is turned by φ about the world y-axis, which takes the body axis
        (0, 0, 1) to (sin φ, 0, cos φ), the body axis b of the plant.
        """
        self._check_x(x)
        half = 0.5 * x[:, 2]
        zero = torch.zeros_like(half)
        return torch.stack((x[:, 0], zero, x[:, 1], zero, torch.sin(half), zero, torch.cos(half)), dim=1)

    def input_bounds(self):
        P = self.params
        lo = torch.tensor([P.thrust_min, -P.gimbal_max], dtype=torch.float64)
        hi = torch.tensor([P.thrust_max, P.gimbal_max], dtype=torch.float64)
        return lo, hi

    def hover_thrust(self) -> float:
        """Nominal total weight (m₁ + m_f) g in N."""
        return (self.params.dry_mass + self.params.slosh_mass) * self.params.gravity

    def operating_points(self):
        return {
            "hover": lambda: (
                torch.zeros(8, dtype=torch.float64),
                torch.tensor([self.hover_thrust(), 0.0], dtype=torch.float64),
            )
        }


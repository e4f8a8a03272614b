"""A plain numpy implementation of one controller step, written from the paper's equations
and docs/controller.md independently of the kernel's factoring, recurrences and loops: the
kernel is checked against it.

The RBF basis here is the Gaussian of eq. 28 evaluated, for every node of the grid, on the
five inputs (x1, x2, x1d, ẋ1d, x2d) against the node's five-dimensional centre
(θ_a, ω_v, θ_a, ω_v, ω_v), times the Gaussian of the desired acceleration ẍ1d against α_l;
then restricted to the window (the nodes within ``window`` grid steps of the most active
node along each of the three directions) and normalised to sum 1. The kernel instead
multiplies three one-dimensional factors computed by ratios.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from kneectl.config import Config
from kneectl.control.model import nominal_model


@dataclass
class ReferenceController:
    c1: float
    c2: float
    tau2: float
    period: float
    gamma: float
    sigma: float
    m_hat: float
    g_hat: float
    torque_max: float
    weight_limit: float
    slew_per_period: float
    velocity_max: float
    acceleration_max: float
    angle_centres: np.ndarray  # rad
    velocity_centres: np.ndarray  # rad/s
    acceleration_centres: np.ndarray  # rad/s²
    b_angle: float
    b_velocity: float
    b_acceleration: float
    window: int = 2
    rbf_on: bool = True
    freeze_when_limited: bool = True
    x2d: float | None = None
    u_prev: float = 0.0
    w: np.ndarray = field(default_factory=lambda: np.zeros(0))

    def __post_init__(self) -> None:
        a, v, acc = np.meshgrid(
            np.arange(len(self.angle_centres)),
            np.arange(len(self.velocity_centres)),
            np.arange(len(self.acceleration_centres)),
            indexing="ij",
        )
        # node n = (a·n_v + v)·n_l + l, the weight vector's order
        self.index = np.stack([a.ravel(), v.ravel(), acc.ravel()], axis=1)
        th = self.angle_centres[self.index[:, 0]]
        om = self.velocity_centres[self.index[:, 1]]
        self.centres5 = np.stack([th, om, th, om, om], axis=1)  # (x1, x2, x1d, ẋ1d, x2d)
        self.widths5 = np.array(
            [self.b_angle, self.b_velocity, self.b_angle, self.b_velocity, self.b_velocity]
        )
        self.alpha_centres = self.acceleration_centres[self.index[:, 2]]
        if len(self.w) == 0:
            self.w = np.zeros(len(self.index))

    def phi(self, inputs5: np.ndarray, ddx1d: float) -> np.ndarray:
        d = (inputs5[None, :] - self.centres5) / self.widths5[None, :]
        log_phi = -0.5 * np.sum(d * d, axis=1)
        log_phi -= 0.5 * ((ddx1d - self.alpha_centres) / self.b_acceleration) ** 2
        # the window: in each direction, the node of largest activation and its neighbours
        x1, x2, x1d, dx1d, x2d = inputs5
        th, om, al = self.angle_centres, self.velocity_centres, self.acceleration_centres
        best = (
            int(np.argmin((x1 - th) ** 2 + (x1d - th) ** 2)),
            int(np.argmin((x2 - om) ** 2 + (dx1d - om) ** 2 + (x2d - om) ** 2)),
            int(np.argmin((ddx1d - al) ** 2)),
        )
        inside = np.all(np.abs(self.index - np.array(best)[None, :]) <= self.window, axis=1)
        result = np.zeros(len(log_phi))
        result[inside] = np.exp(log_phi[inside] - log_phi[inside].max())
        normalised: np.ndarray = result / result.sum()
        return normalised

    def step(
        self, x1: float, x2: float, x1d: float, dx1d: float, ddx1d: float
    ) -> dict[str, float]:
        z1 = x1 - x1d  # eq. 21
        x2bar = -self.c1 * z1 + dx1d  # eq. 22
        command = float(np.clip(x2bar, -self.velocity_max, self.velocity_max))
        if self.x2d is None:
            self.x2d = command  # eq. 23, x2d(0) = x̄2(0)
        x2d = self.x2d
        # eq. 23 over one period of a held input: the exact step, as a rate
        alpha = 1.0 - math.exp(-self.period / self.tau2)
        dx2d = alpha * (command - x2d) / self.period
        dx2d = float(np.clip(dx2d, -self.acceleration_max, self.acceleration_max))
        z2 = x2 - x2d  # eq. 24
        phi = np.zeros(len(self.w))
        f_hat = 0.0
        if self.rbf_on:
            phi = self.phi(np.array([x1, x2, x1d, dx1d, x2d]), ddx1d)
            f_hat = float(self.w @ phi)  # eq. 28
        u_req = -self.c2 * z2 + self.m_hat * dx2d + self.g_hat * math.sin(x1) + f_hat  # eq. 27
        u_sat = float(np.clip(u_req, -self.torque_max, self.torque_max))
        slew = self.slew_per_period
        u = float(np.clip(u_sat, self.u_prev - slew, self.u_prev + slew))
        saturated = u_sat != u_req
        slew_limited = u != u_sat
        adapted = self.rbf_on and not ((saturated or slew_limited) and self.freeze_when_limited)
        if adapted:
            # eq. 29, dW/dt = -Γ(φ z2 + θ φ W): semi-implicit over one period, then projected
            k = self.period * self.gamma
            w = (self.w - k * phi * z2) / (1.0 + k * self.sigma * phi)
            self.w = np.clip(w, -self.weight_limit, self.weight_limit)
        self.x2d = x2d + self.period * dx2d
        self.u_prev = u
        return {
            "z1": z1,
            "x2bar": x2bar,
            "x2d": x2d,
            "dx2d": dx2d,
            "z2": z2,
            "f_hat": f_hat,
            "u_request": u_req,
            "u": u,
            "saturated": float(saturated),
            "w_norm": float(np.linalg.norm(self.w)),
            "slew_limited": float(slew_limited),
            "adapted": float(adapted),
        }


def reference_from_config(
    cfg: Config, *, rbf_on: bool | None = None, w: np.ndarray | None = None
) -> ReferenceController:
    """The reference with the config's gains, limits and grid (read from the config, not
    from the kernel's parameter vector)."""
    ctl = cfg.controller
    rbf = ctl.rbf
    _true, nominal = nominal_model(cfg.model)
    return ReferenceController(
        c1=ctl.c1_per_s,
        c2=ctl.c2_nms_per_rad,
        tau2=ctl.tau2_s,
        period=cfg.loop.period_s,
        gamma=ctl.adaptation_gain,
        sigma=ctl.sigma_modification,
        m_hat=nominal.inertia_kgm2,
        g_hat=nominal.gravity_moment_nm,
        torque_max=cfg.limits.torque_max_nm,
        weight_limit=ctl.weight_limit_nm,
        slew_per_period=ctl.torque_slew_nm_per_ms * cfg.loop.period_s * 1000.0,
        velocity_max=math.radians(cfg.limits.velocity_max_dps),
        acceleration_max=ctl.virtual_acceleration_max_rad_s2,
        angle_centres=np.radians(rbf.angle_centres_deg.values()),
        velocity_centres=np.radians(rbf.velocity_centres_dps.values()),
        acceleration_centres=np.asarray(rbf.acceleration_centres_rad_s2.values()),
        b_angle=math.radians(rbf.angle_width_deg),
        b_velocity=math.radians(rbf.velocity_width_dps),
        b_acceleration=rbf.acceleration_width_rad_s2,
        rbf_on=rbf.enabled if rbf_on is None else rbf_on,
        freeze_when_limited=ctl.freeze_adaptation_when_saturated,
        w=np.zeros(rbf.node_count) if w is None else w.copy(),
    )

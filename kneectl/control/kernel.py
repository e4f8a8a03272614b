"""The fused per-cycle controller step: one numba call, preallocated arrays, no allocation.

One call of :func:`control_step` does, in this order (paper section 4.2, docs/controller.md):

1. desired trajectory x1d, ẋ1d, ẍ1d at time t                        (trajectory.evaluate)
2. z1 = x1 - x1d                                                      (eq. 21)
3. x̄2 = -c1 z1 + ẋ1d                                                  (eq. 22)
   limited to ±limits.velocity_max_dps: the command filter never asks for more
4. first-order filter τ2 ẋ2d + x2d = x̄2, x2d(0) = x̄2(0)                (eq. 23)
   over one period of a held x̄2 the filter moves by (1 - e^(-T/τ2))(x̄2 - x2d) exactly;
   ẋ2d is that step over T (the rate the plant must follow over the coming period),
   limited to ±virtual_acceleration_max
5. z2 = x2 - x2d                                                      (eq. 24)
6. f̂ = Ŵᵀ φ2(x1, x2, x1d, ẋ1d, x2d; ẍ1d), normalised Gaussian basis  (eq. 28 + ẍ1d)
7. u = -c2 z2 + M̂ ẋ2d + Ĉ x2d + Ĝ(x1) + f̂, with Ĉ = C_r = 0            (eq. 27)
8. u saturated at ±u_max and slew-limited to ±Δ per period around the previous u
9. Ŵ̇ = -Γ(φ2 z2 + θ Ŵ), semi-implicit Euler over one period, each weight then projected
   onto [-W_max, W_max]                                                (eq. 29)
   Ŵ_i ← clip((Ŵ_i - TΓ φ_i z2)/(1 + TΓθ φ_i), ±W_max). While the torque is limited
   (saturated or slew-limited) the update can be frozen (anti-windup, config). ‖Ŵ‖² is kept
   in the state and changed by what the update changed (a NaN weight makes it NaN).

The basis. The nodes lie on a grid of angle values θ_a, velocity values ω_v and acceleration
values α_l. Node (a, v, l) is the Gaussian of the paper's five inputs and of the desired
acceleration ẍ1d (our addition: docs/controller.md §4 says why)

    φ_avl ∝ exp(-[(x1-θ_a)² + (x1d-θ_a)²]/(2b_θ²) - [(x2-ω_v)² + (ẋ1d-ω_v)² + (x2d-ω_v)²]/(2b_ω²)
                - (ẍ1d - α_l)²/(2b_α²)).

The basis is normalised (Σφ = 1), so f̂ interpolates the weights and |f̂| ≤ W_max. Such a
Gaussian factors exactly, and normalised, the factors that do not depend on the centre
cancel: φ_avl = A_a(m_θ) V_v(m_ω) C_l(ẍ1d), each a normalised one-dimensional Gaussian of a
mean, m_θ = (x1 + x1d)/2 and m_ω = (x2 + ẋ1d + x2d)/3. Each factor is evaluated on the
2·RBF_WINDOW + 1 nodes around its nearest centre (the rest weigh less than e⁻⁶ of the
nearest at the configured widths, docs/controller.md §4), so a step costs 15 exponentials
and 125 weights, whatever the grid's size. The tests check this against a numpy reference
that evaluates the five-dimensional Gaussian of every node.
"""

from __future__ import annotations

import math

import numpy as np

from kneectl.config import Config
from kneectl.control.model import nominal_model
from kneectl.control.trajectory import evaluate
from kneectl.jit import njit

__all__ = ["RBF_WINDOW", "ControllerArrays", "control_step", "reset_controller"]

RBF_WINDOW = 2  # nodes each side of the nearest centre, in each of the three directions
_WIDTH = 2 * RBF_WINDOW + 1

# --- parameter vector p ---------------------------------------------------------------------
P_C1 = 0  # 1/s
P_C2 = 1  # N·m·s/rad
P_TAU2 = 2  # s
P_FILTER_ALPHA = 3  # 1 - exp(-T/τ2)
P_PERIOD = 4  # s
P_GAMMA = 5  # Γ
P_SIGMA = 6  # θ of eq. 29
P_M_HAT = 7  # kg·m²
P_G_HAT = 8  # N·m, Ĝ = P_G_HAT · sin x1
P_TORQUE_MAX = 9  # N·m
P_RBF_ON = 10  # 1.0 / 0.0
P_FREEZE_WHEN_SATURATED = 11  # 1.0 / 0.0: no update while the torque is limited
P_WEIGHT_LIMIT = 12  # N·m, the projection's bound on every |Ŵ_i|
P_SLEW_PER_PERIOD = 13  # N·m the torque may change in one period
P_VELOCITY_MAX = 14  # rad/s, bound on the virtual control x̄2
P_ACCELERATION_MAX = 15  # rad/s², bound on ẋ2d
# three grids, each (first centre, spacing Δ, count, 2kΔ, kΔ², exp(-2kΔ²)) for the factor
# exp(-k (m - centre)²)
P_GRID_ANGLE = 16  # rad; m = (x1 + x1d)/2, k = 1/b_θ²
P_GRID_VELOCITY = 22  # rad/s; m = (x2 + ẋ1d + x2d)/3, k = 3/(2 b_ω²)
P_GRID_ACCELERATION = 28  # rad/s²; m = ẍ1d, k = 1/(2 b_α²)
P_SIZE = 34

# --- input vector (written by the caller each cycle) ----------------------------------------
I_TIME_S = 0  # trajectory time, s
I_ANGLE_RAD = 1  # measured knee angle x1
I_VELOCITY_RAD_S = 2  # measured knee velocity x2
INPUT_SIZE = 3

# --- state vector s -------------------------------------------------------------------------
S_X2D = 0  # filter state x2d, rad/s
S_INITIALISED = 1  # 0.0 until the first step has set x2d(0) = x̄2(0)
S_U_PREV = 2  # N·m, the torque of the previous step (the slew limit's reference)
S_W_NORM_SQ = 3  # ‖Ŵ‖², kept with the weights: each update adds what it changed
STATE_SIZE = 4

# --- output vector out ----------------------------------------------------------------------
O_X1D = 0  # rad
O_DX1D = 1  # rad/s
O_DDX1D = 2  # rad/s²
O_Z1 = 3  # rad
O_X2BAR = 4  # rad/s (before the command filter's velocity bound)
O_X2D = 5  # rad/s (the filter output used in this step)
O_DX2D = 6  # rad/s²
O_Z2 = 7  # rad/s
O_F_HAT = 8  # N·m
O_U_REQUEST = 9  # N·m, before saturation and slew limit
O_U = 10  # N·m, limited: the torque to send
O_SATURATED = 11  # 1.0 when the torque limit bound u
O_W_NORM = 12  # ‖Ŵ‖ after the update
O_SLEW_LIMITED = 13  # 1.0 when the slew limit bound u
O_ADAPTED = 14  # 1.0 when the weights were updated in this step
OUT_SIZE = 15

BASIS_SIZE = 3 * _WIDTH  # scratch: the three normalised factors on their windows


@njit(cache=True, nogil=True, inline="always")
def _factor(  # pragma: no cover - jitted
    p: np.ndarray, grid: int, m: float, basis: np.ndarray, offset: int
) -> tuple[int, int]:
    """Normalised exp(-k (m - c_i)²) on the window around the centre c_j nearest to m,
    written to basis[offset:offset + count]; returns (first node index, count).

    Relative to the nearest node, whose factor is 1: the neighbours follow by ratios
    g_(i±1)/g_i = exp(k(±2Δ d_i - Δ²)), each the last times exp(-2kΔ²), so a factor costs
    two exponentials. Going outward from the nearest node every ratio is at most 1: no
    overflow, and far outside the grid the edge node alone remains."""
    first = p[grid]
    step = p[grid + 1]
    n = int(p[grid + 2])
    two_k_step = p[grid + 3]  # 2kΔ
    k_step2 = p[grid + 4]  # kΔ²
    q = p[grid + 5]  # exp(-2kΔ²)
    j = math.floor((m - first) / step + 0.5)  # the nearest centre, clamped to the grid
    if j < 0:
        j = 0
    elif j > n - 1:
        j = n - 1
    lo = j - RBF_WINDOW if j > RBF_WINDOW else 0
    hi = j + RBF_WINDOW if j + RBF_WINDOW < n else n - 1
    d = m - (first + j * step)
    at = offset + j - lo
    basis[at] = 1.0
    total = 1.0
    g = 1.0
    ratio = math.exp(two_k_step * d - k_step2)  # towards higher centres
    for i in range(1, hi - j + 1):
        g *= ratio
        basis[at + i] = g
        total += g
        ratio *= q
    g = 1.0
    ratio = math.exp(-two_k_step * d - k_step2)  # towards lower centres
    for i in range(1, j - lo + 1):
        g *= ratio
        basis[at - i] = g
        total += g
        ratio *= q
    count = hi - lo + 1
    inverse = 1.0 / total
    for i in range(count):
        basis[offset + i] *= inverse
    return lo, count


@njit(cache=True, nogil=True, fastmath=False)
def control_step(  # pragma: no cover - jitted; checked against tests' numpy reference
    p: np.ndarray,
    traj: np.ndarray,
    inputs: np.ndarray,
    state: np.ndarray,
    w: np.ndarray,
    basis: np.ndarray,
    out: np.ndarray,
) -> None:
    """One controller cycle; the limited joint torque u (N·m) is left in out[O_U].

    Every argument is a preallocated float64 array and nothing is returned, so a call from
    Python creates no Python object at all. ``inputs`` holds time, x1 and x2 (I_* indices);
    ``basis`` is scratch of BASIS_SIZE floats for the three factors of the basis.
    """
    x1 = inputs[I_ANGLE_RAD]
    x2 = inputs[I_VELOCITY_RAD_S]
    evaluate(traj, inputs[I_TIME_S], out)  # out[0:3] = x1d, ẋ1d, ẍ1d
    x1d = out[O_X1D]
    dx1d = out[O_DX1D]
    period = p[P_PERIOD]

    z1 = x1 - x1d  # eq. 21
    x2bar = -p[P_C1] * z1 + dx1d  # eq. 22
    v_max = p[P_VELOCITY_MAX]
    x2cmd = v_max if x2bar > v_max else (-v_max if x2bar < -v_max else x2bar)
    if state[S_INITIALISED] == 0.0:
        state[S_X2D] = x2cmd  # eq. 23 initial condition
        state[S_INITIALISED] = 1.0
    x2d = state[S_X2D]
    dx2d = p[P_FILTER_ALPHA] * (x2cmd - x2d) / period  # eq. 23 over one held period
    a_max = p[P_ACCELERATION_MAX]
    if dx2d > a_max:
        dx2d = a_max
    elif dx2d < -a_max:
        dx2d = -a_max
    z2 = x2 - x2d  # eq. 24

    rbf_on = p[P_RBF_ON] != 0.0
    f_hat = 0.0
    lo_a = lo_v = lo_l = n_a = n_v = n_l = 0
    n_vel = int(p[P_GRID_VELOCITY + 2])
    n_acc = int(p[P_GRID_ACCELERATION + 2])
    if rbf_on:  # eq. 28
        lo_a, n_a = _factor(p, P_GRID_ANGLE, 0.5 * (x1 + x1d), basis, 0)
        lo_v, n_v = _factor(p, P_GRID_VELOCITY, (x2 + dx1d + x2d) / 3.0, basis, _WIDTH)
        lo_l, n_l = _factor(p, P_GRID_ACCELERATION, out[O_DDX1D], basis, 2 * _WIDTH)
        for ia in range(n_a):
            ga = basis[ia]
            for iv in range(n_v):
                row = ((lo_a + ia) * n_vel + lo_v + iv) * n_acc + lo_l
                s = 0.0
                for il in range(n_l):
                    s += w[row + il] * basis[2 * _WIDTH + il]
                f_hat += ga * basis[_WIDTH + iv] * s

    # eq. 27 with Ĉ_r = 0 (C_r = 0 in eq. 19)
    u_request = -p[P_C2] * z2 + p[P_M_HAT] * dx2d + p[P_G_HAT] * math.sin(x1) + f_hat
    u_max = p[P_TORQUE_MAX]
    u_sat = u_max if u_request > u_max else (-u_max if u_request < -u_max else u_request)
    saturated = u_sat != u_request
    u_prev = state[S_U_PREV]
    slew = p[P_SLEW_PER_PERIOD]
    u = u_sat
    if u > u_prev + slew:
        u = u_prev + slew
    elif u < u_prev - slew:
        u = u_prev - slew
    elif math.isnan(u_prev):  # no reference: NaN (then 0 is sent and the daemon faults,
        u = u_prev  # stages.torque_output), not a full step past the slew limit
    slew_limited = u != u_sat

    adapted = rbf_on and not ((saturated or slew_limited) and p[P_FREEZE_WHEN_SATURATED] != 0.0)
    if adapted:  # eq. 29, then the projection
        k_gain = period * p[P_GAMMA]
        k_leak = k_gain * p[P_SIGMA]
        w_max = p[P_WEIGHT_LIMIT]
        change = 0.0  # of ‖Ŵ‖²: Σ (new - old)(new + old) over the weights updated
        for ia in range(n_a):
            ga = basis[ia]
            for iv in range(n_v):
                gav = ga * basis[_WIDTH + iv]
                row = ((lo_a + ia) * n_vel + lo_v + iv) * n_acc + lo_l
                for il in range(n_l):
                    phi = gav * basis[2 * _WIDTH + il]
                    j = row + il
                    wj = w[j] - k_gain * phi * z2
                    if k_leak != 0.0:
                        wj /= 1.0 + k_leak * phi
                    if wj > w_max:
                        wj = w_max
                    elif wj < -w_max:
                        wj = -w_max
                    change += (wj - w[j]) * (wj + w[j])
                    w[j] = wj
        state[S_W_NORM_SQ] += change
    w_norm_sq = state[S_W_NORM_SQ]
    if w_norm_sq < 0.0:  # rounding, with every weight near 0; a NaN stays NaN
        w_norm_sq = 0.0

    state[S_X2D] = x2d + period * dx2d  # eq. 23: the exact step unless rate-limited
    state[S_U_PREV] = u

    out[O_Z1] = z1
    out[O_X2BAR] = x2bar
    out[O_X2D] = x2d
    out[O_DX2D] = dx2d
    out[O_Z2] = z2
    out[O_F_HAT] = f_hat
    out[O_U_REQUEST] = u_request
    out[O_U] = u
    out[O_SATURATED] = 1.0 if saturated else 0.0
    out[O_W_NORM] = math.sqrt(w_norm_sq)
    out[O_SLEW_LIMITED] = 1.0 if slew_limited else 0.0
    out[O_ADAPTED] = 1.0 if adapted else 0.0


@njit(cache=True, nogil=True)
def reset_controller(state: np.ndarray, w: np.ndarray) -> None:  # pragma: no cover - jitted
    """Forget the filter state, the previous torque and the learned weights (in place, from
    inside the cycle): the next step starts the filter at x̄2 and the torque from 0."""
    state[:] = 0.0
    w[:] = 0.0


def _grid(p: np.ndarray, at: int, values: tuple[float, ...], scale: float, k: float) -> None:
    step = (values[1] - values[0]) * scale if len(values) > 1 else 1.0  # one centre: any
    p[at] = values[0] * scale
    p[at + 1] = step
    p[at + 2] = len(values)
    p[at + 3] = 2.0 * k * step
    p[at + 4] = k * step * step
    p[at + 5] = math.exp(-2.0 * k * step * step)


class ControllerArrays:
    """The preallocated arrays one controller instance works on, built from the config.

    Built once, outside the cycle. A cycle writes ``inputs`` and calls
    ``control_step(p, traj, inputs, state, w, basis, out)``. ``reset()`` clears the filter,
    the previous torque and the weights.
    """

    __slots__ = ("basis", "inputs", "out", "p", "shape", "state", "w")

    def __init__(self, cfg: Config, *, rbf_enabled: bool | None = None) -> None:
        ctl = cfg.controller
        rbf = ctl.rbf
        _true, nominal = nominal_model(cfg.model)
        period_s = cfg.loop.period_s
        p = np.zeros(P_SIZE)
        p[P_C1] = ctl.c1_per_s
        p[P_C2] = ctl.c2_nms_per_rad
        p[P_TAU2] = ctl.tau2_s
        p[P_FILTER_ALPHA] = -math.expm1(-period_s / ctl.tau2_s)
        p[P_PERIOD] = period_s
        p[P_GAMMA] = ctl.adaptation_gain
        p[P_SIGMA] = ctl.sigma_modification
        p[P_M_HAT] = nominal.inertia_kgm2
        p[P_G_HAT] = nominal.gravity_moment_nm
        p[P_TORQUE_MAX] = cfg.limits.torque_max_nm
        enabled = rbf.enabled if rbf_enabled is None else rbf_enabled
        p[P_RBF_ON] = 1.0 if enabled else 0.0
        p[P_FREEZE_WHEN_SATURATED] = 1.0 if ctl.freeze_adaptation_when_saturated else 0.0
        p[P_WEIGHT_LIMIT] = ctl.weight_limit_nm
        p[P_SLEW_PER_PERIOD] = ctl.torque_slew_nm_per_ms * period_s * 1000.0
        p[P_VELOCITY_MAX] = math.radians(cfg.limits.velocity_max_dps)
        p[P_ACCELERATION_MAX] = ctl.virtual_acceleration_max_rad_s2
        b_angle = math.radians(rbf.angle_width_deg)
        b_velocity = math.radians(rbf.velocity_width_dps)
        b_acceleration = rbf.acceleration_width_rad_s2
        angle = rbf.angle_centres_deg.values()
        velocity = rbf.velocity_centres_dps.values()
        acceleration = rbf.acceleration_centres_rad_s2.values()
        _grid(p, P_GRID_ANGLE, angle, math.pi / 180.0, 1.0 / b_angle**2)
        _grid(p, P_GRID_VELOCITY, velocity, math.pi / 180.0, 1.5 / b_velocity**2)
        _grid(p, P_GRID_ACCELERATION, acceleration, 1.0, 0.5 / b_acceleration**2)
        self.p = p
        self.shape = (len(angle), len(velocity), len(acceleration))
        self.inputs = np.zeros(INPUT_SIZE)
        self.state = np.zeros(STATE_SIZE)
        self.w = np.zeros(rbf.node_count)  # node (a, v, l) at (a·n_v + v)·n_l + l
        self.basis = np.zeros(BASIS_SIZE)
        self.out = np.zeros(OUT_SIZE)

    @property
    def node_count(self) -> int:
        return int(self.w.shape[0])

    def step(self, traj: np.ndarray, t_s: float, angle_rad: float, velocity_rad_s: float) -> float:
        """Convenience for tests and simulations (it boxes floats: not for the 1 kHz cycle)."""
        self.inputs[I_TIME_S] = t_s
        self.inputs[I_ANGLE_RAD] = angle_rad
        self.inputs[I_VELOCITY_RAD_S] = velocity_rad_s
        control_step(self.p, traj, self.inputs, self.state, self.w, self.basis, self.out)
        return float(self.out[O_U])

    def reset(self) -> None:
        """Forget the filter state, the previous torque and the learned weights (in place)."""
        self.state[:] = 0.0
        self.w[:] = 0.0
        self.out[:] = 0.0

    def set_weights(self, values: np.ndarray | float) -> None:
        """Write the weights (tests, tools) and the ‖Ŵ‖² the step keeps with them: the step
        adds only what it changes, so a write to ``w`` that bypasses this leaves O_W_NORM
        wrong (never the torque). The cycle itself only ever resets them."""
        self.w[:] = values
        self.state[S_W_NORM_SQ] = float(np.dot(self.w, self.w))

    def restart_filter(self) -> None:
        """Re-initialise the filter at the next step (x2d = x̄2), keeping the weights."""
        self.state[S_INITIALISED] = 0.0

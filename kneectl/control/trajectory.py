"""Desired knee trajectories: normal gait, minimum-jerk jog and hold.

A trajectory is a small float64 vector (``TRAJ_SIZE`` long, preallocated by its owner) that
the jitted :func:`evaluate` reads to give x1d, ẋ1d and ẍ1d at any time, writing into a
caller's array: nothing is allocated per call. Building a trajectory (a command arriving,
``kneectl simulate`` starting) happens outside the cycle and writes the vector in place.

Kinds
-----
HOLD     ``[kind, angle_rad]``
GAIT     ``[kind, t0_s, omega_rad_s, K, a0, a1..aK, b1..bK]``: the Fourier series
         x1d(t) = a0 + Σ_k a_k cos(kω(t-t0)) + b_k sin(kω(t-t0)), fitted to normative data
         (kneectl/control/normative_gait.py) and mapped affinely onto the configured range.
         Smooth (C^∞), hence continuous to the second derivative, periodic by construction.
QUINTIC  ``[kind, t0_s, duration_s, c0..c5]``: x(s) = Σ c_i s^i with s = (t-t0)/T in [0, 1],
         holding x(0) before and x(1) after. From rest it is the minimum-jerk profile
         x0 + h(10s³ - 15s⁴ + 6s⁵); from motion it ends at rest with zero acceleration.
"""

from __future__ import annotations

import math

import numpy as np

from kneectl.config import GaitConfig
from kneectl.control.normative_gait import KNEE_FLEXION_DEG
from kneectl.jit import njit

__all__ = [
    "GAIT",
    "HOLD",
    "QUINTIC",
    "TRAJ_SIZE",
    "GaitShape",
    "evaluate",
    "gait_cycle_s",
    "gait_shape",
    "minimum_jerk_duration_s",
    "new_trajectory",
    "sample",
    "set_gait",
    "set_hold",
    "set_jog",
    "set_quintic",
]

HOLD = 0.0
GAIT = 1.0
QUINTIC = 2.0

MAX_HARMONICS = 24
TRAJ_SIZE = 5 + 2 * MAX_HARMONICS

# Peak speed of the rest-to-rest minimum-jerk profile is 15/8 · h / T.
MIN_JERK_PEAK_SPEED_FACTOR = 15.0 / 8.0


@njit(cache=True, nogil=True)
def evaluate(traj: np.ndarray, t_s: float, out: np.ndarray) -> None:  # pragma: no cover - jitted
    """Write x1d (rad), ẋ1d (rad/s), ẍ1d (rad/s²) at time ``t_s`` into out[0:3]."""
    kind = traj[0]
    if kind == GAIT:
        phase = traj[2] * (t_s - traj[1])
        omega = traj[2]
        harmonics = int(traj[3])
        x = traj[4]
        v = 0.0
        a = 0.0
        # cos(kφ), sin(kφ) by the angle-addition recurrence from cos φ, sin φ: two
        # trigonometric calls per step instead of 2K (the error grows like k·ε, 1e-15 here)
        c1 = math.cos(phase)
        s1 = math.sin(phase)
        c = c1
        s = s1
        for k in range(1, harmonics + 1):
            ak = traj[4 + k]
            bk = traj[4 + harmonics + k]
            kw = k * omega
            x += ak * c + bk * s
            v += kw * (bk * c - ak * s)
            a -= kw * kw * (ak * c + bk * s)
            c, s = c * c1 - s * s1, s * c1 + c * s1
        out[0] = x
        out[1] = v
        out[2] = a
    elif kind == QUINTIC:
        duration = traj[2]
        s = (t_s - traj[1]) / duration
        if s <= 0.0:
            out[0] = traj[3]
            out[1] = traj[4] / duration
            out[2] = 2.0 * traj[5] / (duration * duration)
            return
        if s >= 1.0:
            s = 1.0
        c0 = traj[3]
        c1 = traj[4]
        c2 = traj[5]
        c3 = traj[6]
        c4 = traj[7]
        c5 = traj[8]
        x = c0 + s * (c1 + s * (c2 + s * (c3 + s * (c4 + s * c5))))
        dx = c1 + s * (2.0 * c2 + s * (3.0 * c3 + s * (4.0 * c4 + s * 5.0 * c5)))
        ddx = 2.0 * c2 + s * (6.0 * c3 + s * (12.0 * c4 + s * 20.0 * c5))
        if s >= 1.0:
            dx = 0.0
            ddx = 0.0
        out[0] = x
        out[1] = dx / duration
        out[2] = ddx / (duration * duration)
    else:
        out[0] = traj[1]
        out[1] = 0.0
        out[2] = 0.0


def new_trajectory(hold_angle_rad: float = 0.0) -> np.ndarray:
    """A trajectory vector holding ``hold_angle_rad``."""
    traj = np.zeros(TRAJ_SIZE)
    set_hold(traj, hold_angle_rad)
    return traj


def set_hold(traj: np.ndarray, angle_rad: float) -> None:
    write_hold(traj, angle_rad)


# --- gait -----------------------------------------------------------------------------------


class GaitShape:
    """Fourier coefficients (rad) of one gait cycle, mapped onto the configured angle range."""

    __slots__ = ("a", "b", "harmonics")

    def __init__(self, a: np.ndarray, b: np.ndarray) -> None:
        self.a = a  # a[0] is the mean, a[k] the cos(k·) coefficient
        self.b = b  # b[0] unused, b[k] the sin(k·) coefficient
        self.harmonics = len(a) - 1


def _fourier_fit(samples: np.ndarray, harmonics: int) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares truncated Fourier series of equally spaced periodic samples (= the DFT)."""
    n = len(samples)
    if harmonics >= n // 2:
        raise ValueError(f"{harmonics} harmonics need more than {n} samples")
    spectrum = np.fft.rfft(samples) / n
    a = np.zeros(harmonics + 1)
    b = np.zeros(harmonics + 1)
    a[0] = spectrum[0].real
    a[1:] = 2.0 * spectrum[1 : harmonics + 1].real
    b[1:] = -2.0 * spectrum[1 : harmonics + 1].imag
    return a, b


def _series(a: np.ndarray, b: np.ndarray, phase: np.ndarray) -> np.ndarray:
    k = np.arange(1, len(a))
    values: np.ndarray = (
        a[0] + np.cos(np.outer(phase, k)) @ a[1:] + np.sin(np.outer(phase, k)) @ b[1:]
    )
    return values


def gait_shape(cfg: GaitConfig) -> GaitShape:
    """Fit the normative curve with ``cfg.harmonics`` harmonics, then map its extremes onto
    [min_angle_deg, max_angle_deg] (the paper's 0-60° range of motion)."""
    a, b = _fourier_fit(np.asarray(KNEE_FLEXION_DEG), cfg.harmonics)
    dense = _series(a, b, np.linspace(0.0, 2.0 * math.pi, 4096, endpoint=False))
    lo, hi = float(dense.min()), float(dense.max())
    gain = math.radians(cfg.max_angle_deg - cfg.min_angle_deg) / (hi - lo)
    a = a * gain
    b = b * gain
    a[0] += math.radians(cfg.min_angle_deg) - lo * gain
    return GaitShape(a, b)


def gait_cycle_s(cfg: GaitConfig, speed_kph: float) -> float:
    """Gait cycle time from walking speed: T = T_ref · (v / v_ref)^(-α).

    The power law passes through the paper's point (1 km/h, 2.8 s) and, with the configured
    α = 0.548, through a natural-cadence stride of 1.14 s at 5.15 km/h (see docs/controller.md).
    """
    if not speed_kph > 0.0:
        raise ValueError(f"walking speed must be positive, got {speed_kph}")
    ratio = speed_kph / cfg.reference_speed_kph
    return float(cfg.reference_cycle_s * ratio ** (-cfg.cycle_speed_exponent))


def set_gait(traj: np.ndarray, shape: GaitShape, t0_s: float, cycle_s: float) -> None:
    k = shape.harmonics
    traj[:] = 0.0
    traj[0] = GAIT
    traj[1] = t0_s
    traj[2] = 2.0 * math.pi / cycle_s
    traj[3] = k
    traj[4] = shape.a[0]
    traj[5 : 5 + k] = shape.a[1:]
    traj[5 + k : 5 + 2 * k] = shape.b[1:]


# --- quintic / jog ----------------------------------------------------------------------------


@njit(cache=True, nogil=True)
def write_quintic(  # pragma: no cover - jitted; set_quintic is its checked entry point
    traj: np.ndarray,
    t0_s: float,
    duration_s: float,
    x0_rad: float,
    xf_rad: float,
    v0_rad_s: float,
    a0_rad_s2: float,
) -> None:
    """Quintic from (x0, v0, a0) at t0 to (xf, 0, 0) at t0 + duration (duration > 0)."""
    h = xf_rad - x0_rad
    vT = v0_rad_s * duration_s
    aT2 = a0_rad_s2 * duration_s * duration_s
    traj[:] = 0.0
    traj[0] = QUINTIC
    traj[1] = t0_s
    traj[2] = duration_s
    traj[3] = x0_rad
    traj[4] = vT
    traj[5] = 0.5 * aT2
    traj[6] = 10.0 * h - 6.0 * vT - 1.5 * aT2
    traj[7] = -15.0 * h + 8.0 * vT + 1.5 * aT2
    traj[8] = 6.0 * h - 3.0 * vT - 0.5 * aT2


@njit(cache=True, nogil=True)
def write_hold(traj: np.ndarray, angle_rad: float) -> None:  # pragma: no cover - jitted
    traj[:] = 0.0
    traj[0] = HOLD
    traj[1] = angle_rad


@njit(cache=True, nogil=True)
def write_gait(  # pragma: no cover - jitted
    traj: np.ndarray, template: np.ndarray, t0_s: float, cycle_s: float
) -> None:
    """A gait from a template written by :func:`set_gait` (its shape), at t0 and cycle_s."""
    traj[:] = template
    traj[1] = t0_s
    traj[2] = 2.0 * math.pi / cycle_s


@njit(cache=True, nogil=True)
def minimum_jerk_time_s(  # pragma: no cover - jitted
    distance_rad: float, max_speed_rad_s: float, min_s: float
) -> float:
    """Shortest rest-to-rest minimum-jerk duration within the speed bound (bound > 0)."""
    return max(min_s, MIN_JERK_PEAK_SPEED_FACTOR * abs(distance_rad) / max_speed_rad_s)


def set_quintic(
    traj: np.ndarray,
    t0_s: float,
    duration_s: float,
    x0_rad: float,
    xf_rad: float,
    v0_rad_s: float = 0.0,
    a0_rad_s2: float = 0.0,
) -> None:
    """Quintic from (x0, v0, a0) at t0 to (xf, 0, 0) at t0 + duration."""
    if not duration_s > 0.0:
        raise ValueError(f"duration must be positive, got {duration_s}")
    write_quintic(traj, t0_s, duration_s, x0_rad, xf_rad, v0_rad_s, a0_rad_s2)


def minimum_jerk_duration_s(
    distance_rad: float, max_speed_rad_s: float, min_s: float = 0.2
) -> float:
    """Shortest rest-to-rest minimum-jerk duration whose peak speed stays within the bound."""
    if not max_speed_rad_s > 0.0:
        raise ValueError(f"speed bound must be positive, got {max_speed_rad_s}")
    return float(minimum_jerk_time_s(distance_rad, max_speed_rad_s, min_s))


def set_jog(
    traj: np.ndarray, t0_s: float, from_rad: float, to_rad: float, max_speed_rad_s: float
) -> float:
    """Minimum-jerk jog from rest at ``from_rad`` to rest at ``to_rad``; returns its duration."""
    duration = minimum_jerk_duration_s(to_rad - from_rad, max_speed_rad_s)
    set_quintic(traj, t0_s, duration, from_rad, to_rad)
    return duration


def sample(traj: np.ndarray, times_s: np.ndarray) -> np.ndarray:
    """(len(times), 3) array of x1d, ẋ1d, ẍ1d: for plots and tests, not for the cycle."""
    result = np.empty((len(times_s), 3))
    for i, t in enumerate(times_s):
        evaluate(traj, float(t), result[i])
    return result


def gait_rest_phase(shape: GaitShape) -> tuple[float, float]:
    """(phase rad, x1d rad) of the point of the gait where ẋ1d = 0 and |ẍ1d| is smallest.

    A gait started or ended there meets a hold with no jump in desired velocity, and with
    the smallest jump in desired acceleration of all such points.
    """
    phases = np.linspace(0.0, 2.0 * math.pi, 20000, endpoint=False)
    k = np.arange(1, shape.harmonics + 1)
    cos = np.cos(np.outer(phases, k))
    sin = np.sin(np.outer(phases, k))
    rate = sin @ (-k * shape.a[1:]) + cos @ (k * shape.b[1:])  # d x / d phase
    accel = -(cos @ (k * k * shape.a[1:]) + sin @ (k * k * shape.b[1:]))
    crossings = np.nonzero(np.sign(rate) != np.sign(np.roll(rate, -1)))[0]
    if len(crossings) == 0:  # pragma: no cover - a gait always turns round
        raise ValueError("the gait has no point of zero velocity")
    best = crossings[np.argmin(np.abs(accel[crossings]))]
    # refine between the two samples around the sign change
    j = (best + 1) % len(phases)
    r0, r1 = rate[best], rate[j]
    phase = float(phases[best] + (phases[1] - phases[0]) * r0 / (r0 - r1))
    angle = float(shape.a[0] + np.cos(phase * k) @ shape.a[1:] + np.sin(phase * k) @ shape.b[1:])
    return phase, angle

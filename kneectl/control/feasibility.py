"""Is a gait feasible before it starts? Its predicted peak torque and knee speed.

The axis moves three things (docs/controller.md §7):

- the exoskeleton link as the ``model`` section describes it: M_r and G_r of eq. 19 (the
  link as it is, not the deliberately wrong 0.3 M_r, 0.4 G_r the controller is given);
- the wearer's shank and foot (the ``wearer`` section, Winter's table in
  kneectl/anthropometry.py);
- the motor's rotor through the gear, J_rotor·N² (``drive``).

Along the gait's desired trajectory the torque that moves them is τ(t) = J ẍ1d + G sin x1d;
and since a stop can come at any point of the gait (a ``stop``, a lapsed lease, SIGTERM) and
ends holding the leg where it is, the peak is taken as at least the holding torque at the
gait's most flexed angle, G sin x1d. Friction, the passive knee and the feedback's own
effort are not in it: they are what the margin (``trajectory.gait.limit_fraction``, 0.8) is
for. A gait is admissible when its peak torque and its peak |ẋ1d| stay within that fraction
of ``limits.torque_max_nm`` and ``limits.velocity_max_dps``, and its speed within
``trajectory.gait.max_speed_kph``.

With the holding torque in it the peak torque never falls as the speed rises (the dynamic
peak is convex in 1/T², and at T → ∞ it is the holding torque), nor does the knee speed, so
the admissible speeds are exactly those up to the highest one, which the reply names.

Everything here is a pure function of the config: the daemon asks :func:`admit_gait`
before a gait starts and sends the refusal's ``reason`` back as it is.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from kneectl.config import Config, GaitConfig, WearerConfig
from kneectl.control import trajectory as tr
from kneectl.control.axis import AxisModel, axis_model

__all__ = [
    "Admission",
    "AxisModel",
    "GaitLoad",
    "admit_gait",
    "axis_model",
    "gait_load",
    "highest_admissible_speed_kph",
]

PHASE_SAMPLES = 2000  # per gait cycle: the peak is found within 0.05 % of the cycle
SPEED_STEP_KPH = 0.01  # resolution of the highest admissible speed

TORQUE = "torque"
VELOCITY = "velocity"
MAX_SPEED = "max_speed"


@dataclass(frozen=True, slots=True)
class GaitLoad:
    """The gait's demand on the axis at one walking speed."""

    speed_kph: float
    cycle_s: float
    peak_torque_nm: float
    peak_velocity_dps: float


class _Shape:
    """The gait's angle and its derivatives per unit phase rate, sampled once: at cycle time
    T the velocity is ``dphase / T`` and the acceleration ``ddphase / T²``."""

    def __init__(self, gait: GaitConfig) -> None:
        traj = tr.new_trajectory()
        tr.set_gait(traj, tr.gait_shape(gait), 0.0, 1.0)
        s = tr.sample(traj, np.arange(PHASE_SAMPLES) / PHASE_SAMPLES)
        s.flags.writeable = False  # shared by every admission of this gait (_shape)
        self.angle_rad = s[:, 0]
        self.dphase = s[:, 1]  # rad per cycle fraction (the velocity at T = 1 s)
        self.ddphase = s[:, 2]

    def load(self, model: AxisModel, cfg: Config, speed_kph: float) -> GaitLoad:
        cycle_s = tr.gait_cycle_s(cfg.trajectory.gait, speed_kph)
        holding = model.gravity_moment_nm * np.sin(self.angle_rad)
        torque = model.inertia_kgm2 * self.ddphase / cycle_s**2 + holding
        return GaitLoad(
            speed_kph=speed_kph,
            cycle_s=cycle_s,
            peak_torque_nm=float(max(np.max(np.abs(torque)), np.max(np.abs(holding)))),
            peak_velocity_dps=math.degrees(float(np.max(np.abs(self.dphase)))) / cycle_s,
        )


@functools.lru_cache(maxsize=8)
def _shape(gait: GaitConfig) -> _Shape:
    """One sampling per gait shape (a daemon has one): sampling it takes ~6 ms jitted and
    ~20 ms in plain Python (the daemon on its ahead-of-time cycle, kneectl/jit.py), twice per
    gait request before this cache."""
    return _Shape(gait)


def gait_load(cfg: Config, model: AxisModel, speed_kph: float) -> GaitLoad:
    """Peak torque and peak knee speed of the configured gait at ``speed_kph``."""
    return _shape(cfg.trajectory.gait).load(model, cfg, speed_kph)


def _bounds(cfg: Config) -> tuple[float, float]:
    fraction = cfg.trajectory.gait.limit_fraction
    return fraction * cfg.limits.torque_max_nm, fraction * cfg.limits.velocity_max_dps


def _violations(cfg: Config, load: GaitLoad) -> list[str]:
    torque_nm, velocity_dps = _bounds(cfg)
    found = []
    if load.speed_kph > cfg.trajectory.gait.max_speed_kph:
        found.append(MAX_SPEED)
    if load.peak_velocity_dps > velocity_dps:
        found.append(VELOCITY)
    if load.peak_torque_nm > torque_nm:
        found.append(TORQUE)
    return found


def highest_admissible_speed_kph(cfg: Config, model: AxisModel) -> tuple[float, str | None]:
    """The highest admissible speed (to 0.01 km/h; 0 if none is), and the criterion that
    stops the next step up: "torque", "velocity" or, when the scan reaches it, "max_speed".
    The scan is upward from 0.01 km/h (admissibility is monotone in speed, see above)."""
    shape = _shape(cfg.trajectory.gait)
    top = cfg.trajectory.gait.max_speed_kph
    steps = math.floor(top / SPEED_STEP_KPH + 1e-9)
    best = 0.0
    for i in range(1, steps + 1):
        speed = i * SPEED_STEP_KPH
        found = _violations(cfg, shape.load(model, cfg, speed))
        if found:
            return best, found[-1] if len(found) == 1 else _first_binding(found)
        best = speed
    return best, MAX_SPEED


def _first_binding(found: list[str]) -> str:
    # scanning upward, several criteria can fail at the same step; torque is named first
    # because a torque the axis cannot give is the harder limit
    return TORQUE if TORQUE in found else found[0]


@dataclass(frozen=True, slots=True)
class Admission:
    """Whether a gait may start, and the one line that says why not."""

    admissible: bool
    reason: str  # "" when admissible; the reply text of a refusal otherwise
    limited_by: str | None  # "torque", "velocity" or "max_speed" when refused
    load: GaitLoad
    torque_bound_nm: float
    velocity_bound_dps: float
    highest_admissible_speed_kph: float
    who: str


def admit_gait(
    cfg: Config,
    speed_kph: float,
    wearer: WearerConfig | None = None,
    *,
    reflected_rotor: bool = True,
) -> Admission:
    """Predict the gait at ``speed_kph`` for ``wearer`` (default: the config's) and decide.

    ``reflected_rotor=False`` leaves the motor's rotor out (only for a simulation of the
    idealised plant, which has none)."""
    if not speed_kph > 0.0:
        raise ValueError(f"walking speed must be positive, got {speed_kph}")
    who = cfg.wearer if wearer is None else wearer
    model = axis_model(cfg, who, reflected_rotor=reflected_rotor)
    load = gait_load(cfg, model, speed_kph)
    torque_nm, velocity_dps = _bounds(cfg)
    highest, binding = highest_admissible_speed_kph(cfg, model)
    found = _violations(cfg, load)
    limited_by: str | None = None
    reason = ""
    if found:
        # name the criterion that binds first on the way up, if it is among those broken here
        limited_by = binding if binding in found else _first_binding(found)
        reason = _refusal(cfg, speed_kph, load, model, limited_by, highest)
    return Admission(
        admissible=not found,
        reason=reason,
        limited_by=limited_by,
        load=load,
        torque_bound_nm=torque_nm,
        velocity_bound_dps=velocity_dps,
        highest_admissible_speed_kph=highest,
        who=model.who,
    )


def _refusal(
    cfg: Config, speed_kph: float, load: GaitLoad, model: AxisModel, limited_by: str, highest: float
) -> str:
    fraction = cfg.trajectory.gait.limit_fraction
    torque_nm, velocity_dps = _bounds(cfg)
    if limited_by == MAX_SPEED:
        why = f"above trajectory.gait.max_speed_kph = {cfg.trajectory.gait.max_speed_kph:g} km/h"
    elif limited_by == VELOCITY:
        why = (
            f"its peak knee speed would be {load.peak_velocity_dps:.0f} °/s, above "
            f"{fraction:g} × limits.velocity_max_dps = {velocity_dps:.0f} °/s"
        )
    else:
        why = (
            f"its peak torque would be {load.peak_torque_nm:.1f} N·m (link, {model.who}, "
            f"motor rotor), above {fraction:g} × limits.torque_max_nm = {torque_nm:.1f} N·m"
        )
    if highest > 0.0:
        then = f"the highest admissible speed for {model.who} is {highest:.2f} km/h"
    else:
        then = f"no walking speed is admissible for {model.who}"
    return f"gait at {speed_kph:g} km/h refused: {why}; {then}"

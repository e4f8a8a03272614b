"""The true physics of the exoskeleton link and the wearer's leg: one plant for
``kneectl simulate`` and for ``firmware_sim``.

    J θ̈ = τ - G sin θ - k_p (θ - θ_p) - b θ̇ - F_c tanh(θ̇/ω_c) + τ_stop(θ, θ̇)

J: link inertia about the knee (eq. 19), plus the wearer's shank and foot, plus the motor's
   reflected inertia J_rotor·N² when the drive train is modelled;
G: gravity moment of link, shank and foot (eq. 19 from the potential of eq. 17);
k_p, θ_p, b: the wearer's passive knee stiffness, rest angle and damping (with a wearer only),
   plus the gear's viscous friction;
F_c: the gear's Coulomb friction, smoothed over ω_c so that the ODE stays Lipschitz;
τ_stop: the exoskeleton's mechanical end stops, a stiff spring-damper outside
   [end_stop_min, end_stop_max].

The state is ``[θ rad, θ̇ rad/s]``; :func:`advance` integrates it by fixed-step RK4 with the
torque held (zero-order hold) over the call.
"""

from __future__ import annotations

import math

import numpy as np

from kneectl.anthropometry import leg_segments
from kneectl.config import Config
from kneectl.control.model import gravity_moment_nm, inertia_about_knee_kgm2
from kneectl.jit import njit

__all__ = [
    "PlantDescription",
    "acceleration",
    "advance",
    "describe_plant",
    "plant_vector",
    "required_torque_nm",
]

# plant vector indices
K_INERTIA = 0  # kg·m²
K_GRAVITY = 1  # N·m
K_STIFFNESS = 2  # N·m/rad
K_REST = 3  # rad
K_DAMPING = 4  # N·m·s/rad
K_COULOMB = 5  # N·m
K_COULOMB_VELOCITY = 6  # rad/s, smoothing of the Coulomb term
K_STOP_MIN = 7  # rad
K_STOP_MAX = 8  # rad
K_STOP_STIFFNESS = 9  # N·m/rad
K_STOP_DAMPING = 10  # N·m·s/rad
PLANT_SIZE = 11

COULOMB_SMOOTHING_RAD_S = 0.02


@njit(cache=True, nogil=True)
def _resisting_nm(pp: np.ndarray, angle: float, velocity: float) -> float:  # pragma: no cover
    """Every torque but the inertial one: gravity, passive knee, friction, end stops."""
    tau = pp[K_GRAVITY] * math.sin(angle)
    tau += pp[K_STIFFNESS] * (angle - pp[K_REST]) + pp[K_DAMPING] * velocity
    tau += pp[K_COULOMB] * math.tanh(velocity / pp[K_COULOMB_VELOCITY])
    if angle < pp[K_STOP_MIN]:
        tau += pp[K_STOP_STIFFNESS] * (angle - pp[K_STOP_MIN]) + pp[K_STOP_DAMPING] * velocity
    elif angle > pp[K_STOP_MAX]:
        tau += pp[K_STOP_STIFFNESS] * (angle - pp[K_STOP_MAX]) + pp[K_STOP_DAMPING] * velocity
    return float(tau)


@njit(cache=True, nogil=True)
def acceleration(
    pp: np.ndarray, angle: float, velocity: float, torque_nm: float
) -> float:  # pragma: no cover
    """θ̈ (rad/s²) for the given state and joint torque."""
    return float((torque_nm - _resisting_nm(pp, angle, velocity)) / pp[K_INERTIA])


@njit(cache=True, nogil=True)
def required_torque_nm(
    pp: np.ndarray, angle: float, velocity: float, acceleration_rad_s2: float
) -> float:  # pragma: no cover
    """The joint torque that gives θ̈ = ``acceleration_rad_s2`` in this state (the inverse of
    :func:`acceleration`): what `kneectl simulate` compares the controller's model with."""
    return float(pp[K_INERTIA] * acceleration_rad_s2 + _resisting_nm(pp, angle, velocity))


@njit(cache=True, nogil=True)
def advance(  # pragma: no cover - jitted
    pp: np.ndarray, state: np.ndarray, torque_nm: float, step_s: float, steps: int
) -> None:
    """Integrate ``steps`` RK4 steps of ``step_s`` with constant torque, in place."""
    x = state[0]
    v = state[1]
    h = step_s
    for _ in range(steps):
        a1 = acceleration(pp, x, v, torque_nm)
        x2 = x + 0.5 * h * v
        v2 = v + 0.5 * h * a1
        a2 = acceleration(pp, x2, v2, torque_nm)
        x3 = x + 0.5 * h * v2
        v3 = v + 0.5 * h * a2
        a3 = acceleration(pp, x3, v3, torque_nm)
        x4 = x + h * v3
        v4 = v + h * a3
        a4 = acceleration(pp, x4, v4, torque_nm)
        x += h / 6.0 * (v + 2.0 * v2 + 2.0 * v3 + v4)
        v += h / 6.0 * (a1 + 2.0 * a2 + 2.0 * a3 + a4)
    state[0] = x
    state[1] = v


class PlantDescription:
    """What the plant is made of, for reports: parts and their totals."""

    __slots__ = ("gravity_moment_nm", "inertia_kgm2", "parts", "subject")

    def __init__(self, subject: str, parts: dict[str, tuple[float, float]]) -> None:
        self.subject = subject
        self.parts = parts  # name -> (inertia kg·m², gravity moment N·m)
        self.inertia_kgm2 = sum(i for i, _ in parts.values())
        self.gravity_moment_nm = sum(g for _, g in parts.values())


def describe_plant(
    cfg: Config, subject: str | None = None, drive_train: bool = False
) -> PlantDescription:
    """The parts of the plant for a subject ('none', 'A', 'B', 'C'; default: the config's)."""
    plant = cfg.plant
    g = cfg.model.gravity_mps2
    name = plant.subject if subject is None else subject
    parts: dict[str, tuple[float, float]] = {
        "exoskeleton link": (
            inertia_about_knee_kgm2(
                plant.link_mass_kg, plant.link_inertia_kgm2, plant.link_com_distance_m
            ),
            gravity_moment_nm(plant.link_mass_kg, plant.link_com_distance_m, g),
        )
    }
    if name != "none":
        if name not in plant.subjects:
            raise ValueError(f"unknown subject {name!r}; the config has {sorted(plant.subjects)}")
        person = plant.subjects[name]
        leg = leg_segments(person.height_m, person.mass_kg, g)
        parts[f"subject {name} shank and foot"] = (
            leg.inertia_about_knee_kgm2,
            leg.gravity_moment_nm,
        )
    if drive_train and plant.include_reflected_motor_inertia:
        reflected = cfg.drive.motor_rotor_inertia_kgm2 * cfg.drive.gear_ratio**2
        parts["motor rotor, reflected through the gear"] = (reflected, 0.0)
    return PlantDescription(name, parts)


def plant_vector(cfg: Config, subject: str | None = None, drive_train: bool = False) -> np.ndarray:
    """The plant parameter vector for :func:`advance`.

    ``drive_train=False`` is the paper's section 5.1 plant (link, and wearer if any);
    ``True`` adds the gear friction and the reflected motor inertia (firmware_sim).
    """
    plant = cfg.plant
    described = describe_plant(cfg, subject, drive_train)
    pp = np.zeros(PLANT_SIZE)
    pp[K_INERTIA] = described.inertia_kgm2
    pp[K_GRAVITY] = described.gravity_moment_nm
    pp[K_COULOMB_VELOCITY] = COULOMB_SMOOTHING_RAD_S
    if described.subject != "none":
        pp[K_STIFFNESS] = plant.knee_passive_stiffness_nm_per_rad
        pp[K_REST] = math.radians(plant.knee_passive_rest_angle_deg)
        pp[K_DAMPING] = plant.knee_passive_damping_nms_per_rad
    if drive_train:
        pp[K_DAMPING] += plant.viscous_friction_nms_per_rad
        pp[K_COULOMB] = plant.coulomb_friction_nm
    pp[K_STOP_MIN] = math.radians(plant.end_stop_min_deg)
    pp[K_STOP_MAX] = math.radians(plant.end_stop_max_deg)
    pp[K_STOP_STIFFNESS] = plant.end_stop_stiffness_nm_per_rad
    pp[K_STOP_DAMPING] = plant.end_stop_damping_nms_per_rad
    return pp

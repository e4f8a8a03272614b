"""What the axis moves, as the daemon knows it: the link (``model``), the wearer's shank and
foot (``wearer``, Winter's table) and the motor's rotor through the gear (``drive``).

No numpy, no numba: the config's own check (the learning condition, kneectl/config.py) uses
it while the file is loaded, and a client that only reads the config pays nothing for it.
"""

from __future__ import annotations

from dataclasses import dataclass

from kneectl.anthropometry import leg_segments
from kneectl.config import Config, WearerConfig
from kneectl.control.model import gravity_moment_nm, inertia_about_knee_kgm2

__all__ = ["AxisModel", "axis_model"]


@dataclass(frozen=True, slots=True)
class AxisModel:
    """What the axis moves: J θ̈ + G sin θ, and who that is (for the reply)."""

    inertia_kgm2: float
    gravity_moment_nm: float
    who: str


def axis_model(
    cfg: Config, wearer: WearerConfig | None, *, reflected_rotor: bool = True
) -> AxisModel:
    """Link (``model``) + the wearer's shank and foot (if worn) + the reflected rotor."""
    m = cfg.model
    inertia = inertia_about_knee_kgm2(m.link_mass_kg, m.link_inertia_kgm2, m.link_com_distance_m)
    gravity = gravity_moment_nm(m.link_mass_kg, m.link_com_distance_m, m.gravity_mps2)
    who = "the exoskeleton alone"
    if wearer is not None and wearer.worn:
        leg = leg_segments(wearer.height_m, wearer.mass_kg, m.gravity_mps2)
        inertia += leg.inertia_about_knee_kgm2
        gravity += leg.gravity_moment_nm
        who = f"a wearer of {wearer.height_m * 100:.0f} cm, {wearer.mass_kg:g} kg"
    if reflected_rotor:
        inertia += cfg.drive.motor_rotor_inertia_kgm2 * cfg.drive.gear_ratio**2
    return AxisModel(inertia, gravity, who)

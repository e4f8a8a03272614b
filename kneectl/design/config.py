"""The design tool's input file (``etc/design.yaml``), loaded into typed, frozen objects.

Same rules as the main configuration (kneectl/config.py, whose schema helper this uses):
units in every name, every key required, unknown keys refused, and any problem reported as
one :class:`~kneectl.config.ConfigError` naming the key path.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

from kneectl.config import (
    ConfigError,
    SubjectConfig,
    between,
    default_path,
    ge,
    gt,
    one_of,
    parse_document,
    read_document,
    required,
)

__all__ = [
    "BufferConfig",
    "DesignConfig",
    "HipConfig",
    "StiffnessConfig",
    "TranslationConfig",
    "WearerConfig",
    "default_design_config_path",
    "load_design_config",
    "parse_design_config",
]

@dataclasses.dataclass(frozen=True, slots=True)
class BufferConfig:
    """The vertical buffer of section 3.2 (eqs. 12-15)."""

    m0_kg: float = required(ge(0))  # m_0 of Figure 5: the point mass at the top of the chain
    m1_kg: float = required(ge(0))  # m_1 of Figure 5: the link above the buffer
    landing_height_m: float = required(ge(0))  # h_off
    max_compression_m: float = required(gt(0))  # h_max
    damping_ratio: float = required(between(0.0, 0.99))  # c_c / c_critical (NBR: 0.15)
    compression_time_bound_s: float = required(gt(0))  # the 0.17 s of stance compression

    def _check(self, path: str) -> None:
        if not self.m0_kg + self.m1_kg > 0.0:
            prefix = f"{path}." if path else ""
            raise ConfigError(f"{prefix}m1_kg", "m0_kg + m1_kg must be positive")


# Whose thigh and shank the chain carries (Winter's segment fractions): a wearer as the main
# config's subjects of paper Table 1 are, with the same keys and ranges.
WearerConfig = SubjectConfig


@dataclasses.dataclass(frozen=True, slots=True)
class HipConfig:
    """The parametric hip flexion curve (kneectl/design/gait_inputs.py): three key values."""

    heel_strike_deg: float = required(between(-90, 120))
    extension_peak_deg: float = required(between(-90, 120))
    extension_peak_percent: float = required(between(0, 100))
    flexion_peak_deg: float = required(between(-90, 120))
    flexion_peak_percent: float = required(between(0, 100))

    def _check(self, path: str) -> None:
        if not 0.0 < self.extension_peak_percent < self.flexion_peak_percent < 100.0:
            raise ConfigError(
                f"{path}.flexion_peak_percent",
                "need 0 < extension_peak_percent < flexion_peak_percent < 100",
            )
        if not self.flexion_peak_deg > self.extension_peak_deg:
            raise ConfigError(f"{path}.flexion_peak_deg", "must exceed extension_peak_deg")


@dataclasses.dataclass(frozen=True, slots=True)
class TranslationConfig:
    """The leg translations Δx, Δy (section 2.1, Figure 2) and their cubic fits."""

    frame: str = required(one_of("thigh", "shank"))  # axes the Δx, Δy points are measured in
    fit_min_deg: float = required(between(-60, 150))  # window of the default knots that are fitted
    fit_max_deg: float = required(between(-60, 150))

    def _check(self, path: str) -> None:
        if not self.fit_max_deg > self.fit_min_deg:
            raise ConfigError(f"{path}.fit_max_deg", "must be greater than fit_min_deg")


@dataclasses.dataclass(frozen=True, slots=True)
class StiffnessConfig:
    """The cross-configuration springs of section 3.1 (eqs. 1-6)."""

    speed_kph: float = required(gt(0))
    samples_per_cycle: int = required(between(16, 100000))
    csv_gait_harmonics: int = required(between(1, 24))
    wearer: WearerConfig = required()  # noqa: RUF009 (a required nested section)
    hip: HipConfig = required()  # noqa: RUF009 (a required nested section)
    translations: TranslationConfig = required()  # noqa: RUF009 (a required nested section)


@dataclasses.dataclass(frozen=True, slots=True)
class DesignConfig:
    gravity_mps2: float = required(gt(0))
    buffer: BufferConfig = required()  # noqa: RUF009 (a required nested section)
    stiffness: StiffnessConfig = required()  # noqa: RUF009 (a required nested section)


def parse_design_config(text: str, source: str = "<string>") -> DesignConfig:
    """Parse and validate a design YAML document. Raises ConfigError naming what is wrong."""
    return parse_document(text, DesignConfig, source)


SOURCE_TREE_DESIGN_CONFIG = Path(__file__).resolve().parents[2] / "etc" / "design.yaml"
SYSTEM_DESIGN_CONFIG = Path("/etc/kneectl/design.yaml")


def default_design_config_path() -> Path:
    """``$KNEECTL_DESIGN_CONFIG``, else /etc/kneectl/design.yaml, else the source tree's etc/."""
    return default_path("KNEECTL_DESIGN_CONFIG", SYSTEM_DESIGN_CONFIG, SOURCE_TREE_DESIGN_CONFIG)


def load_design_config(path: str | os.PathLike[str] | None = None) -> DesignConfig:
    """Load the design file at ``path`` (or the default, see default_design_config_path)."""
    file = Path(path) if path is not None else default_design_config_path()
    return parse_design_config(read_document(file, "design"), str(file))

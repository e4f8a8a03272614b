"""The one configuration file, loaded into typed, frozen objects.

Every number carries its unit in its name. The loader is driven by the dataclass fields
below: a field's type says what YAML value it takes, its metadata says which values are
allowed, and a class's ``_check`` method holds the rules that relate two fields (limits in
the right order). Anything else in the file (an unknown key, a wrong type, a value out of
range) is refused with a :class:`ConfigError` that names the key path, so a bad file never
reaches the bus.
"""

from __future__ import annotations

import dataclasses
import math
import os
import typing
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, TypeVar

import yaml

from kneectl.bus.timing import cycle_answer_wire_s

__all__ = [
    "BENCH_PROFILE",
    "ENVELOPE",
    "LOST_DETECTION_MAX_S",
    "QUICK_STOP_RAMP_CODES",
    "Bound",
    "BusConfig",
    "Check",
    "Config",
    "ConfigError",
    "ControllerConfig",
    "DaemonConfig",
    "DriveConfig",
    "GaitConfig",
    "Grid",
    "JogConfig",
    "LimitsConfig",
    "LoopConfig",
    "ModelConfig",
    "PlantConfig",
    "RbfConfig",
    "SensorConfig",
    "SimulationConfig",
    "SimulatorConfig",
    "SubjectConfig",
    "TrajectoryConfig",
    "WearerConfig",
    "between",
    "build",
    "check_envelope",
    "default_config_path",
    "default_path",
    "edited_yaml",
    "ge",
    "gt",
    "load_config",
    "lost_detections_s",
    "most_lost_cycles",
    "one_of",
    "parse_config",
    "parse_document",
    "profile_changes",
    "read_document",
    "required",
    "resolve_profile",
]


class ConfigError(Exception):
    """A configuration that cannot be used. ``str()`` is one line naming the key path."""

    def __init__(self, key_path: str, problem: str, source: str | None = None) -> None:
        self.key_path = key_path
        self.problem = problem
        self.source = source
        where = f"{source}: " if source else ""
        what = f"{key_path}: " if key_path else ""
        super().__init__(f"{where}{what}{problem}")


# --- the schema helper: field constraints (kneectl/design/config.py uses them too) ---------

Check = Callable[[Any], str | None]  # returns a description of what was expected, or None


def gt(bound: float) -> Check:
    return lambda v: None if v > bound else f"a number > {bound:g}"


def ge(bound: float) -> Check:
    return lambda v: None if v >= bound else f"a number >= {bound:g}"


def between(lo: float, hi: float) -> Check:
    return lambda v: None if lo <= v <= hi else f"a number in [{lo:g}, {hi:g}]"


def one_of(*choices: str) -> Check:
    return lambda v: None if v in choices else "one of " + ", ".join(repr(c) for c in choices)


def required(check: Check | None = None) -> Any:
    """A required field with an optional value check (read by :func:`build`)."""
    return dataclasses.field(metadata={"check": check})


# --- the schema ---------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True, slots=True)
class Grid:
    """Evenly spaced values from ``start`` to ``stop`` inclusive."""

    start: float = required()
    stop: float = required()
    count: int = required(ge(1))

    def _check(self, path: str) -> None:
        if self.count > 1 and not self.stop > self.start:
            raise ConfigError(f"{path}.stop", f"must be greater than start ({self.start:g})")

    def values(self) -> tuple[float, ...]:
        if self.count == 1:
            return (self.start,)
        step = (self.stop - self.start) / (self.count - 1)
        return tuple(self.start + i * step for i in range(self.count))


@dataclasses.dataclass(frozen=True, slots=True)
class ModelConfig:
    """The controller's knowledge of the exoskeleton link (paper eqs. 16-19, section 5.1)."""

    link_mass_kg: float = required(gt(0))
    link_inertia_kgm2: float = required(ge(0))
    link_com_distance_m: float = required(gt(0))
    gravity_mps2: float = required(gt(0))
    nominal_inertia_fraction: float = required(between(0, 10))  # M̂ = fraction · M_r
    nominal_gravity_fraction: float = required(between(0, 10))  # Ĝ = fraction · G_r


@dataclasses.dataclass(frozen=True, slots=True)
class RbfConfig:
    """Layout of the normalised Gaussian RBF network of eq. 28 (docs/controller.md §4):
    nodes on an angle × velocity × desired-acceleration grid, each width the Gaussian's b
    for each of the inputs that compare with that centre."""

    enabled: bool = required()
    angle_centres_deg: Grid = required()
    velocity_centres_dps: Grid = required()
    acceleration_centres_rad_s2: Grid = required()
    angle_width_deg: float = required(gt(0))
    velocity_width_dps: float = required(gt(0))
    acceleration_width_rad_s2: float = required(gt(0))

    def _check(self, path: str) -> None:
        # one acceleration centre is allowed: the network is then one of the paper's five
        # inputs alone (docs/controller.md §4 measures that case)
        for name in ("angle_centres_deg", "velocity_centres_dps"):
            if getattr(self, name).count < 2:
                raise ConfigError(
                    f"{path}.{name}.count", "expected at least 2 centres (a grid needs a spacing)"
                )

    @property
    def node_count(self) -> int:
        return (
            self.angle_centres_deg.count
            * self.velocity_centres_dps.count
            * self.acceleration_centres_rad_s2.count
        )


@dataclasses.dataclass(frozen=True, slots=True)
class ControllerConfig:
    """Gains of the dynamic-surface controller (eqs. 22, 23, 27), the update law (eq. 29) and
    what bounds them at the actuator's limits (docs/controller.md §3, §5)."""

    c1_per_s: float = required(gt(0))
    c2_nms_per_rad: float = required(gt(0))
    tau2_s: float = required(gt(0))
    adaptation_gain: float = required(ge(0))  # Γ
    sigma_modification: float = required(ge(0))  # θ, on the nodes the gait passes
    weight_limit_nm: float = required(gt(0))  # projection: every |Ŵ_i| ≤ this, so |f̂| ≤ this
    freeze_adaptation_when_saturated: bool = required()  # also while slew-limited
    torque_slew_nm_per_ms: float = required(gt(0))
    virtual_acceleration_max_rad_s2: float = required(gt(0))  # rate limit of the eq. 23 filter
    rbf: RbfConfig = required()


@dataclasses.dataclass(frozen=True, slots=True)
class GaitConfig:
    """The normal-gait knee trajectory (kneectl/control/trajectory.py)."""

    reference_speed_kph: float = required(gt(0))
    reference_cycle_s: float = required(gt(0))
    cycle_speed_exponent: float = required(between(0, 2))
    min_angle_deg: float = required()
    max_angle_deg: float = required()
    harmonics: int = required(between(1, 24))
    max_speed_kph: float = required(gt(0))
    # a gait is admitted only if its predicted peak torque and knee speed stay within this
    # fraction of limits.torque_max_nm and limits.velocity_max_dps (BRIEF §2, §4)
    limit_fraction: float = required(between(0.05, 1.0))

    def _check(self, path: str) -> None:
        if not self.max_angle_deg > self.min_angle_deg:
            raise ConfigError(f"{path}.max_angle_deg", "must be greater than min_angle_deg")


@dataclasses.dataclass(frozen=True, slots=True)
class JogConfig:
    default_speed_dps: float = required(gt(0))
    max_speed_dps: float = required(gt(0))

    def _check(self, path: str) -> None:
        if self.default_speed_dps > self.max_speed_dps:
            raise ConfigError(f"{path}.default_speed_dps", "must not exceed max_speed_dps")


@dataclasses.dataclass(frozen=True, slots=True)
class TrajectoryConfig:
    gait: GaitConfig = required()
    jog: JogConfig = required()


@dataclasses.dataclass(frozen=True, slots=True)
class LimitsConfig:
    """The safety table of BRIEF §4, and the soft limits that commands are checked against."""

    angle_min_deg: float = required()
    angle_max_deg: float = required()
    soft_angle_min_deg: float = required()
    soft_angle_max_deg: float = required()
    velocity_max_dps: float = required(gt(0))
    torque_max_nm: float = required(gt(0))
    encoder_disagreement_deg: float = required(gt(0))
    encoder_disagreement_cycles: int = required(ge(1))
    pdo_missing_cycles: int = required(ge(1))
    heartbeat_lost_periods: int = required(ge(1))
    tracking_error_deg: float = required(gt(0))
    overruns_in_row: int = required(ge(1))
    held_cycles_max: int = required(ge(0))  # torque cycles held in a row (no fresh reading)
    # N of M (BRIEF §4): more than N of the last window_cycles fault; M ≤ 62 is one int64
    # of history per rule in the cycle (kneectl/daemon/stages.py: slide)
    window_cycles: int = required(between(2, 62))
    pdo_missing_in_window_max: int = required(ge(0))
    encoder_disagreement_in_window_max: int = required(ge(0))
    held_in_window_max: int = required(ge(0))
    # 0x6077 against the torque sent two periods before: off by more than the band this many
    # SYNCs in a row faults
    torque_following_band_nm: float = required(gt(0))
    torque_following_cycles: int = required(ge(1))
    # a reversal: the torque from beyond +fraction × torque_max_nm to beyond −(it) or back;
    # more than the max in the last window_cycles faults
    torque_reversal_fraction: float = required(between(0.1, 1.0))
    torque_reversals_in_window_max: int = required(ge(1))

    def _check(self, path: str) -> None:
        for key in (
            "pdo_missing_in_window_max",
            "encoder_disagreement_in_window_max",
            "held_in_window_max",
            "torque_reversals_in_window_max",
        ):
            if getattr(self, key) >= self.window_cycles:
                raise ConfigError(
                    f"{path}.{key}",
                    f"must be less than window_cycles ({self.window_cycles}), or it never trips",
                )
        if not self.angle_max_deg > self.angle_min_deg:
            raise ConfigError(f"{path}.angle_max_deg", "must be greater than angle_min_deg")
        if not self.soft_angle_max_deg > self.soft_angle_min_deg:
            raise ConfigError(
                f"{path}.soft_angle_max_deg", "must be greater than soft_angle_min_deg"
            )
        if not (
            self.angle_min_deg <= self.soft_angle_min_deg
            and self.soft_angle_max_deg <= self.angle_max_deg
        ):
            raise ConfigError(
                f"{path}.soft_angle_min_deg",
                "soft limits must lie within the hard limits "
                f"[{self.angle_min_deg:g}, {self.angle_max_deg:g}]",
            )


@dataclasses.dataclass(frozen=True, slots=True)
class LoopConfig:
    period_s: float = required(between(1e-4, 1.0))


@dataclasses.dataclass(frozen=True, slots=True)
class BusConfig:
    """Where the CAN bus is, as python-can spells it, and the node-ids on it (BRIEF §3)."""

    interface: str = required(one_of("socketcan", "udp_multicast", "virtual"))
    channel: str = required()
    # bit/s, as the interface is set (systemd/80-can0.network): the receive window is
    # checked against the cycle's wire time at it, and firmware_sim's wire model uses it
    bitrate: int = required(gt(0))
    drive_node_id: int = required(between(1, 127))
    sensor_node_id: int = required(between(1, 127))
    master_node_id: int = required(between(1, 127))
    heartbeat_period_ms: int = required(between(1, 65535))

    def _check(self, path: str) -> None:
        ids = {self.drive_node_id, self.sensor_node_id, self.master_node_id}
        if len(ids) != 3:
            raise ConfigError(
                f"{path}.sensor_node_id", "node-ids of drive, sensor and master must differ"
            )
        if not self.channel:
            raise ConfigError(f"{path}.channel", "expected a non-empty string")


@dataclasses.dataclass(frozen=True, slots=True)
class DriveConfig:
    """Motor, gear and encoder of the EPOS4 axis: joint torque ↔ per mille, counts ↔ rad."""

    motor_rated_torque_nm: float = required(gt(0))  # 0x6076
    max_torque_permille: int = required(between(1, 32767))  # 0x6072
    gear_ratio: float = required(between(1, 1000))  # motor turns per joint turn
    gear_efficiency: float = required(between(0.01, 1.0))
    encoder_counts_per_turn: int = required(ge(1))  # motor shaft, quadrature counts
    motor_rotor_inertia_kgm2: float = required(ge(0))

    @property
    def joint_torque_per_permille_nm(self) -> float:
        return self.motor_rated_torque_nm * self.gear_ratio * self.gear_efficiency / 1000.0


@dataclasses.dataclass(frozen=True, slots=True)
class SensorConfig:
    """The CiA 406 joint angle sensor on the knee axis."""

    resolution_counts_per_turn: int = required(ge(2))  # 0x6001
    mounting_offset_deg: float = required(between(-360, 360))
    noise_deg: float = required(ge(0))


@dataclasses.dataclass(frozen=True, slots=True)
class SubjectConfig:
    """A wearer (paper Table 1)."""

    height_m: float = required(between(0.5, 2.5))
    mass_kg: float = required(between(10, 250))


@dataclasses.dataclass(frozen=True, slots=True)
class WearerConfig:
    """Who wears the exoskeleton: the daemon predicts each gait's peak torque with this leg
    (kneectl/control/feasibility.py; shank and foot from Winter's table). ``worn: false`` is
    the exoskeleton alone on the bench; height and mass are then not used."""

    worn: bool = required()
    height_m: float = required(between(0.5, 2.5))
    mass_kg: float = required(between(10, 250))


@dataclasses.dataclass(frozen=True, slots=True)
class PlantConfig:
    """The true physics of the exoskeleton link and the wearer's leg (simulation only)."""

    link_mass_kg: float = required(gt(0))
    link_inertia_kgm2: float = required(ge(0))
    link_com_distance_m: float = required(gt(0))
    viscous_friction_nms_per_rad: float = required(ge(0))
    coulomb_friction_nm: float = required(ge(0))
    end_stop_min_deg: float = required()
    end_stop_max_deg: float = required()
    end_stop_stiffness_nm_per_rad: float = required(ge(0))
    end_stop_damping_nms_per_rad: float = required(ge(0))
    knee_passive_stiffness_nm_per_rad: float = required(ge(0))
    knee_passive_damping_nms_per_rad: float = required(ge(0))
    knee_passive_rest_angle_deg: float = required()
    include_reflected_motor_inertia: bool = required()
    subject: str = required(one_of("none", "A", "B", "C"))
    subjects: dict[str, SubjectConfig] = required()

    def _check(self, path: str) -> None:
        if not self.end_stop_max_deg > self.end_stop_min_deg:
            raise ConfigError(f"{path}.end_stop_max_deg", "must be greater than end_stop_min_deg")
        if self.subject != "none" and self.subject not in self.subjects:
            raise ConfigError(f"{path}.subject", f"subject {self.subject!r} is not in subjects")


@dataclasses.dataclass(frozen=True, slots=True)
class SimulationConfig:
    substeps_per_period: int = required(between(1, 1000))
    initial_angle_deg: float = required()
    cycles: int = required(ge(1))
    speed_kph: float = required(gt(0))


def _octal_mode(v: Any) -> str | None:
    try:
        mode = int(v, 8)
    except ValueError:
        return "an octal file mode such as '0660'"
    return None if 0 <= mode <= 0o777 else "an octal file mode such as '0660'"


@dataclasses.dataclass(frozen=True, slots=True)
class DaemonConfig:
    """``kneectl run``: the control socket, telemetry, real-time settings, start-up timing."""

    socket_path: str = required()
    socket_mode: str = required(_octal_mode)  # octal, e.g. "0660"
    socket_group: str = required()  # "" keeps the daemon's own group
    telemetry_dir: str = required()
    state_dir: str = required()  # the latched fault and the torque marker (kept across restarts)
    telemetry_ring_s: float = required(between(1.0, 600.0))
    realtime_priority: int = required(between(0, 99))  # SCHED_FIFO priority; 0: do not ask
    require_realtime: bool = required()  # refuse to start without SCHED_FIFO and mlockall
    cpu: int = required(between(-1, 1023))  # the cycle thread's CPU; -1: any
    rx_window_s: float = required(gt(0))
    state_timeout_s: float = required(gt(0))
    stop_duration_s: float = required(between(0.05, 10.0))
    # a quick stop (a fault, a shutdown) takes the torque off once the joint is slower than
    # this, or after state_timeout_s
    standstill_dps: float = required(gt(0))
    # after a fault's torque off, a drive not torque-free within this loses the master's
    # heartbeat (its 0x1016 consumer stops it) and is sent NMT stop
    fault_torque_free_s: float = required(gt(0))
    boot_timeout_s: float = required(gt(0))
    sdo_timeout_s: float = required(gt(0))
    drive_heartbeat_ms: int = required(between(1, 65535))  # 0x1017 written to the drive
    sensor_heartbeat_ms: int = required(between(1, 65535))
    drive_heartbeat_consumer_ms: int = required(between(1, 65535))  # 0x1016: the master's
    quick_stop_option_code: int = required(between(-32768, 32767))  # 0x605A
    gait_approach_speed_dps: float = required(gt(0))
    max_gait_cycles: int = required(between(1, 100000))
    watchdog_stale_s: float = required(gt(0))  # WATCHDOG=1 only if a cycle met its deadline since

    def _check(self, path: str) -> None:
        if not self.socket_path:
            raise ConfigError(f"{path}.socket_path", "expected a path")
        if not self.state_dir:
            raise ConfigError(f"{path}.state_dir", "expected a path")
        if self.require_realtime and self.realtime_priority == 0:
            raise ConfigError(
                f"{path}.require_realtime",
                "needs daemon.realtime_priority above 0 (0 does not ask for SCHED_FIFO)",
            )


@dataclasses.dataclass(frozen=True, slots=True)
class TelemetryConfig:
    """Trials on disk (kneectl/daemon/telemetry.py, docs/trials.md)."""

    max_total_mb: float = required(between(0.1, 1e7))  # the telemetry directory, all of it
    subject: str = required()  # the wearer's label in each trial's sidecar ("" for none)


@dataclasses.dataclass(frozen=True, slots=True)
class SimulatorConfig:
    """``firmware-sim``: the simulated drive, sensor and leg on the bus (docs/firmware_sim.md)."""

    physics_step_s: float = required(between(1e-6, 1e-3))  # fixed RK4 sub-step, paced by the clock
    idle_tick_s: float = required(between(1e-4, 0.1))  # physics and drive tick between SYNCs
    sync_lost_periods: int = required(between(1, 1000))  # no SYNC this many periods: torque to 0
    master_heartbeat_timeout_ms: int = required(between(0, 65535))  # 0x1016 at boot; 0 = off
    initial_angle_deg: float = required(between(-360, 360))
    monitor_period_s: float = required(between(0.05, 10.0))


@dataclasses.dataclass(frozen=True, slots=True)
class Config:
    model: ModelConfig = required()
    controller: ControllerConfig = required()
    trajectory: TrajectoryConfig = required()
    wearer: WearerConfig = required()
    limits: LimitsConfig = required()
    loop: LoopConfig = required()
    bus: BusConfig = required()
    drive: DriveConfig = required()
    sensor: SensorConfig = required()
    plant: PlantConfig = required()
    simulation: SimulationConfig = required()
    simulator: SimulatorConfig = required()
    daemon: DaemonConfig = required()
    telemetry: TelemetryConfig = required()

    def _check(self, path: str) -> None:
        period_s = self.loop.period_s
        if self.daemon.rx_window_s >= period_s:
            raise ConfigError(
                "daemon.rx_window_s",
                f"must be shorter than the loop period ({period_s:g} s): the cycle needs time "
                "after the window to compute and send",
            )
        answer_s = cycle_answer_wire_s(self.bus.bitrate)
        if self.daemon.rx_window_s <= answer_s:
            raise ConfigError(
                "daemon.rx_window_s",
                f"must be longer than the SYNC and the cycle's TPDOs take on the wire at "
                f"bus.bitrate ({answer_s * 1e6:.0f} µs, worst-case bit stuffing: "
                "kneectl/bus/timing.py): a shorter window ends before they can all be in",
            )
        if self.daemon.drive_heartbeat_consumer_ms <= self.bus.heartbeat_period_ms:
            raise ConfigError(
                "daemon.drive_heartbeat_consumer_ms",
                f"must be longer than the master's heartbeat period bus.heartbeat_period_ms "
                f"({self.bus.heartbeat_period_ms} ms)",
            )
        if self.daemon.gait_approach_speed_dps > self.trajectory.jog.max_speed_dps:
            raise ConfigError(
                "daemon.gait_approach_speed_dps", "must not exceed trajectory.jog.max_speed_dps"
            )
        if self.simulation.speed_kph > self.trajectory.gait.max_speed_kph:
            raise ConfigError(
                "simulation.speed_kph", "must not exceed trajectory.gait.max_speed_kph"
            )
        if self.controller.tau2_s < self.loop.period_s:
            raise ConfigError(
                "controller.tau2_s",
                f"must be at least the loop period ({self.loop.period_s:g} s): "
                "a filter faster than the loop is not a filter",
            )
        self._check_adaptation_condition()
        timeout_ms = self.simulator.master_heartbeat_timeout_ms
        if 0 < timeout_ms <= self.bus.heartbeat_period_ms:
            raise ConfigError(
                "simulator.master_heartbeat_timeout_ms",
                f"must be 0 (off) or longer than bus.heartbeat_period_ms "
                f"({self.bus.heartbeat_period_ms} ms), or the drive faults between heartbeats",
            )
        drive_max_nm = self.drive.max_torque_permille * self.drive.joint_torque_per_permille_nm
        if self.limits.torque_max_nm > drive_max_nm:
            raise ConfigError(
                "limits.torque_max_nm",
                f"exceeds what the drive can give ({drive_max_nm:.1f} N·m at "
                f"drive.max_torque_permille = {self.drive.max_torque_permille})",
            )
        check_envelope(self)
        gait, lim = self.trajectory.gait, self.limits
        # the gait's fit spans exactly [min_angle_deg, max_angle_deg] (kneectl/control/
        # trajectory.py: gait_shape scales it so; tests/kneectl/test_config.py samples it)
        low, high = gait.min_angle_deg, gait.max_angle_deg
        if low < lim.soft_angle_min_deg or high > lim.soft_angle_max_deg:
            raise ConfigError(
                "trajectory.gait.min_angle_deg",
                f"the gait's range [{gait.min_angle_deg:g}, {gait.max_angle_deg:g}]° must lie "
                f"within the soft limits [{lim.soft_angle_min_deg:g}, "
                f"{lim.soft_angle_max_deg:g}]°",
            )


    def _check_adaptation_condition(self) -> None:
        """The network learns only if the error it learns from, z2, is a strictly positive
        real filtering of its own error: c2 > c1 (J - M̂), J the inertia the axis moves
        (docs/controller.md §3). Checked for the configured wearer."""
        from kneectl.control.axis import axis_model  # it imports this module

        inertia_kgm2 = axis_model(self, self.wearer).inertia_kgm2
        nominal_kgm2 = self.model.nominal_inertia_fraction * (
            self.model.link_mass_kg * self.model.link_com_distance_m**2
            + self.model.link_inertia_kgm2
        )
        bound = self.controller.c1_per_s * (inertia_kgm2 - nominal_kgm2)
        if self.controller.rbf.enabled and not self.controller.c2_nms_per_rad > bound:
            raise ConfigError(
                "controller.c2_nms_per_rad",
                f"must exceed c1 × (J − M̂) = {bound:.1f} N·m·s/rad for the configured wearer "
                f"(J = {inertia_kgm2:.2f} kg·m²), or the RBF network cannot learn "
                "(docs/controller.md §3)",
            )


# --- the safety envelope (BRIEF §4): what no config may loosen -------------------------------

LOST_DETECTION_MAX_S = 0.2  # every "lost" detection, and the drive's heartbeat consumer


@dataclasses.dataclass(frozen=True, slots=True)
class Bound:
    """One fixed bound of the envelope: the key it bounds, the bound, and why."""

    key: str
    low: float | None
    high: float | None
    reason: str


# The one table of fixed bounds. A config may tighten each limit, never loosen it past these
# (BRIEF §4); a config outside is refused with the key and the bound, before the bus.
ENVELOPE: tuple[Bound, ...] = (
    Bound("limits.angle_min_deg", -10.0, None, "the exoskeleton's mechanical stop in extension"),
    Bound(
        "limits.angle_max_deg",
        None,
        120.0,
        "the mechanical stop in flexion (and far from the sensor's wrap at ±180°, past which "
        "an upper limit never trips)",
    ),
    Bound(
        "limits.velocity_max_dps",
        None,
        250.0,
        "1.25 × BRIEF §4's 200 °/s; no gait here needs more (2 km/h peaks at 197 °/s), and a "
        "higher trip only lets a runaway go further",
    ),
    Bound(
        "limits.torque_max_nm",
        None,
        60.0,
        "the compiled-in ceiling: BRIEF §4's 60 N·m, the actuator's rating (0x6076 × 0x6072 "
        "through the gear is checked as well)",
    ),
    Bound(
        "limits.tracking_error_deg",
        None,
        20.0,
        "twice BRIEF §4's 10°: past it the check would no longer catch a diverging controller "
        "before the angle limits do",
    ),
    Bound(
        "limits.encoder_disagreement_deg",
        None,
        10.0,
        "a sensor 10° off is a broken sensor; more would let the controller follow it",
    ),
    Bound(
        "limits.torque_following_band_nm",
        None,
        10.0,
        "a sixth of the torque ceiling: a drive further off than that is not following",
    ),
    Bound(
        "trajectory.gait.limit_fraction",
        None,
        0.8,
        "BRIEF §4: a gait's peak speed (and torque) at most 0.8 × the limit, the margin for "
        "the feedback's own effort",
    ),
    Bound(
        "daemon.drive_heartbeat_consumer_ms",
        None,
        LOST_DETECTION_MAX_S * 1000,
        "BRIEF §4: the drive stops by itself within 200 ms of the master's last heartbeat",
    ),
)
# 0x605A codes that brake on a ramp (CiA 402): 1, 5 the slow-down ramp, 2, 6 the quick-stop
# ramp (then SWITCH ON DISABLED, or staying in QUICK STOP ACTIVE). 0 lets the leg fall (the
# power stage off at once); 3, 4, 7, 8 brake at the current or voltage limit, with no ramp.
QUICK_STOP_RAMP_CODES = (1, 2, 5, 6)


def lost_detections_s(cfg: Config) -> tuple[tuple[str, float], ...]:
    """Each "lost" detection and how long it takes at the longest, in seconds (BRIEF §4:
    each ≤ LOST_DETECTION_MAX_S). The N-of-M window's is its length M."""
    lim, period_s = cfg.limits, cfg.loop.period_s
    heartbeat_s = max(cfg.daemon.drive_heartbeat_ms, cfg.daemon.sensor_heartbeat_ms) * 1e-3
    return (
        ("limits.pdo_missing_cycles", lim.pdo_missing_cycles * period_s),
        ("limits.held_cycles_max", (lim.held_cycles_max + 1) * period_s),
        ("limits.window_cycles", lim.window_cycles * period_s),
        ("limits.encoder_disagreement_cycles", lim.encoder_disagreement_cycles * period_s),
        ("limits.overruns_in_row", lim.overruns_in_row * period_s),
        ("limits.torque_following_cycles", lim.torque_following_cycles * period_s),
        # a drive that does not obey is cut off (then its consumer, ≤ 200 ms, stops it)
        ("daemon.fault_torque_free_s", cfg.daemon.fault_torque_free_s),
        ("limits.heartbeat_lost_periods", lim.heartbeat_lost_periods * heartbeat_s),
    )


def most_lost_cycles(period_s: float) -> int:
    """The most cycles a "lost" detection may count at this loop period (the envelope's)."""
    return math.floor(LOST_DETECTION_MAX_S / period_s + 1e-9)


def _value(cfg: Config, key: str) -> Any:
    node: Any = cfg
    for part in key.split("."):
        node = getattr(node, part)
    return node


def check_envelope(cfg: Config) -> None:
    """Refuse a config outside the fixed envelope, naming the key and the bound."""
    for b in ENVELOPE:
        value = _value(cfg, b.key)
        if b.low is not None and value < b.low:
            raise ConfigError(
                b.key, f"{value:g} is below the safety envelope's {b.low:g} ({b.reason})"
            )
        if b.high is not None and value > b.high:
            raise ConfigError(
                b.key, f"{value:g} is above the safety envelope's {b.high:g} ({b.reason})"
            )
    for key, took_s in lost_detections_s(cfg):
        if took_s > LOST_DETECTION_MAX_S + 1e-12:
            raise ConfigError(
                key,
                f"detects a loss after {took_s * 1e3:g} ms, above the safety envelope's "
                f"{LOST_DETECTION_MAX_S * 1e3:g} ms (BRIEF §4: every lost detection; at "
                f"loop.period_s = {cfg.loop.period_s:g} s that is "
                f"{most_lost_cycles(cfg.loop.period_s)} cycles)",
            )
    code = cfg.daemon.quick_stop_option_code
    if code not in QUICK_STOP_RAMP_CODES:
        raise ConfigError(
            "daemon.quick_stop_option_code",
            f"{code} is outside the safety envelope: one of {QUICK_STOP_RAMP_CODES} (a quick "
            "stop that brakes on a ramp; 0 lets the leg fall)",
        )


# --- the schema helper: the generic builder -----------------------------------------------

T = TypeVar("T")


def _describe(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 40 else text[:37] + "..."


def _convert(tp: Any, value: Any, path: str) -> Any:
    origin = typing.get_origin(tp)
    if dataclasses.is_dataclass(tp) and isinstance(tp, type):
        return build(tp, value, path)
    if origin is dict:
        _key_type, value_type = typing.get_args(tp)
        if not isinstance(value, Mapping):
            raise ConfigError(path, f"expected a mapping, got {_describe(value)}")
        return {str(k): _convert(value_type, v, f"{path}.{k}") for k, v in value.items()}
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(path, f"expected true or false, got {_describe(value)}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(path, f"expected an integer, got {_describe(value)}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(path, f"expected a number, got {_describe(value)}")
        if not math.isfinite(value):
            raise ConfigError(path, f"expected a finite number, got {_describe(value)}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(path, f"expected a string, got {_describe(value)}")
        return value
    raise TypeError(f"config schema has an unsupported type at {path}: {tp!r}")


def build(cls: type[T], data: Any, path: str) -> T:
    where = path or "the top level"
    if not isinstance(data, Mapping):
        raise ConfigError(path, f"expected a mapping at {where}, got {_describe(data)}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    for key in data:
        if key not in fields:
            known = ", ".join(fields)
            raise ConfigError(_join(path, str(key)), f"unknown key (expected one of: {known})")
    values: dict[str, Any] = {}
    for name, fld in fields.items():
        key_path = _join(path, name)
        if name not in data:
            raise ConfigError(key_path, "missing")
        value = _convert(hints[name], data[name], key_path)
        check: Check | None = fld.metadata.get("check")
        if check is not None:
            expected = check(value)
            if expected is not None:
                raise ConfigError(key_path, f"expected {expected}, got {_describe(value)}")
        values[name] = value
    obj = cls(**values)
    checker = getattr(obj, "_check", None)
    if checker is not None:
        checker(path)
    return obj


def _join(path: str, name: str) -> str:
    return f"{path}.{name}" if path else name


# --- the schema helper: documents -------------------------------------------------------


def parse_document(text: str, cls: type[T], source: str = "<string>") -> T:
    """Parse a YAML document into ``cls``. Raises ConfigError naming what is wrong. A
    document with ``extends: FILE`` is a profile (see :func:`resolve_profile`)."""
    data = _yaml(text, source)
    try:
        return build(cls, resolve_profile(data, source), "")
    except ConfigError as exc:
        raise ConfigError(exc.key_path, exc.problem, exc.source or source) from None


# libyaml's parser with the safe constructor where PyYAML was built with it (its wheels
# are): the same documents and errors, 1 ms instead of 9 for etc/kneectl.yaml, which the
# daemon's start-up waits for (docs/deployment.md)
SAFE_LOADER: type[yaml.SafeLoader] = getattr(yaml, "CSafeLoader", yaml.SafeLoader)


def _yaml(text: str, source: str) -> Any:
    try:
        data = yaml.load(text, Loader=SAFE_LOADER)  # a safe loader: no Python objects
    except yaml.MarkedYAMLError as exc:
        mark = exc.problem_mark
        where = f"line {mark.line + 1}, column {mark.column + 1}" if mark else "unknown place"
        raise ConfigError("", f"YAML syntax error at {where}: {exc.problem}", source) from None
    except yaml.YAMLError as exc:  # e.g. a character YAML does not allow: one line of it
        raise ConfigError("", f"YAML error: {' '.join(str(exc).split())}", source) from None
    if data is None:
        raise ConfigError("", "the file is empty", source)
    return data


EXTENDS = "extends"


def resolve_profile(data: Any, source: str, seen: tuple[str, ...] = ()) -> Any:
    """A profile is a document that names another (``extends: kneectl.yaml``, relative to the
    profile's own directory) and gives only the keys it changes, in the same sections;
    everything else is the base's, so the two cannot drift apart. A key the base does not
    have is refused (a profile changes values, it adds no keys). The result is checked like
    any document. A document without ``extends`` is returned as it is."""
    if not isinstance(data, Mapping) or EXTENDS not in data:
        return data
    name = data[EXTENDS]
    if not isinstance(name, str) or not name:
        raise ConfigError(EXTENDS, f"expected the base file's name, got {_describe(name)}", source)
    base_path = Path(source).parent / name if source != "<string>" else Path(name)
    base_source = str(base_path)
    if base_source in seen or base_source == source:
        raise ConfigError(EXTENDS, f"{name} extends itself (through {', '.join(seen)})", source)
    base = _yaml(read_document(base_path, "base"), base_source)
    base = resolve_profile(base, base_source, (*seen, source))
    changes = {k: v for k, v in data.items() if k != EXTENDS}
    return _overlay(base, changes, "", source)


def _overlay(base: Any, changes: Mapping[str, Any], path: str, source: str) -> dict[str, Any]:
    if not isinstance(base, Mapping):
        raise ConfigError(path, "is a value in the base file, not a section", source)
    merged = dict(base)
    for key, value in changes.items():
        key_path = _join(path, str(key))
        if key not in base:
            raise ConfigError(key_path, "not in the base file (a profile only changes keys)",
                              source)
        if isinstance(value, Mapping) and isinstance(base[key], Mapping):
            merged[key] = _overlay(base[key], value, key_path, source)
        else:
            merged[key] = value
    return merged


def profile_changes(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The keys a profile changes (dotted paths) and their values, for reports."""
    data = _yaml(read_document(Path(path), "config"), str(path))
    out: dict[str, Any] = {}

    def walk(node: Mapping[str, Any], prefix: str) -> None:
        for key, value in node.items():
            if isinstance(value, Mapping):
                walk(value, _join(prefix, str(key)))
            elif key != EXTENDS or prefix:
                out[_join(prefix, str(key))] = value

    walk(data, "")
    return out


def read_document(file: Path, what: str) -> str:
    """The text of a ``what`` file ("config", "design"); any reason it cannot be read is a
    one-line ConfigError."""
    try:
        return file.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError("", f"{what} file not found", str(file)) from None
    except IsADirectoryError:
        raise ConfigError("", f"is a directory, not a {what} file", str(file)) from None
    except PermissionError:
        raise ConfigError(
            "", f"{what} file is not readable (permission denied)", str(file)
        ) from None
    except UnicodeDecodeError:
        raise ConfigError("", f"{what} file is not UTF-8 text", str(file)) from None


# --- entry points -------------------------------------------------------------------------


def parse_config(text: str, source: str = "<string>") -> Config:
    """Parse and validate a YAML document. Raises ConfigError naming what is wrong."""
    return parse_document(text, Config, source)


def load_config(path: str | os.PathLike[str] | None = None) -> Config:
    """Load the configuration file at ``path`` (or the default, see default_config_path)."""
    file = Path(path) if path is not None else default_config_path()
    return parse_config(read_document(file, "config"), str(file))


SOURCE_TREE_CONFIG = Path(__file__).resolve().parent.parent / "etc" / "kneectl.yaml"
SYSTEM_CONFIG = Path("/etc/kneectl/kneectl.yaml")
# etc/kneectl.yaml with the tolerances of a machine without a real-time kernel: for
# `kneectl demo`, the tests and the tools, and for running firmware-sim and `kneectl run` by
# hand on such a machine (README)
BENCH_PROFILE = SOURCE_TREE_CONFIG.parent / "kneectl-bench.yaml"


def default_path(env_var: str, system: Path, source_tree: Path) -> Path:
    """``$env_var``, else the system's file if it exists, else the source tree's."""
    env = os.environ.get(env_var)
    if env:
        return Path(env)
    return system if system.exists() else source_tree


def default_config_path() -> Path:
    """``$KNEECTL_CONFIG``, else /etc/kneectl/kneectl.yaml, else the source tree's etc/."""
    return default_path("KNEECTL_CONFIG", SYSTEM_CONFIG, SOURCE_TREE_CONFIG)


def edited_yaml(source: str | os.PathLike[str], edits: Mapping[str, Any]) -> str:
    """The YAML of a config file (a profile resolved onto its base) with dotted-path keys
    set, e.g. {"loop.period_s": 0.002}, for the tools and tests that run the daemon with a
    few settings changed. The result is one file, checked like any config when loaded."""
    path = Path(source)
    data = resolve_profile(_yaml(read_document(path, "config"), str(path)), str(path))
    for dotted, value in edits.items():
        *parents, leaf = dotted.split(".")
        node = data
        for key in parents:
            node = node[key]
        if leaf not in node:
            raise ConfigError(dotted, "no such key to edit", str(source))
        node[leaf] = value
    return str(yaml.safe_dump(data, sort_keys=False))


def replace(obj: T, **changes: Any) -> T:
    """dataclasses.replace, typed."""
    return dataclasses.replace(obj, **changes)  # type: ignore[type-var]

"""``kneectl simulate``: the closed loop of the paper's section 5.1 in one process.

The controller runs at the loop period on the fused kernel; the plant is integrated by RK4
in ``substeps_per_period`` steps under a zero-order-hold torque. The controller knows only
the nominal model (0.3 M_r, 0.4 G_r of the bare link); the plant is the true link and, with
a subject, the wearer's shank and foot with passive knee stiffness and damping.

By default the plant is the one firmware_sim plays (:class:`PlantOptions`): the drive train
(the motor's rotor reflected through the gear, gear friction), one period of bus delay (a
synchronous RPDO acts at the next SYNC), and the readings as the bus carries them (the
angle sensor's counts, the drive's velocity in whole motor rpm). ``PlantOptions.ideal()``
is the paper's plant: none of these.

Before it runs, the gait is checked as the daemon checks it (kneectl/control/feasibility.py,
for the simulated subject): an inadmissible one raises :class:`InadmissibleGaitError` unless
``force``.

The loop is jitted (:func:`_closed_loop`): 20 gait cycles at 1 km/h are 56 000 controller
steps and 560 000 RK4 steps.
"""

from __future__ import annotations

import csv
import math
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from kneectl.config import Config, WearerConfig, replace
from kneectl.control import kernel as K
from kneectl.control import trajectory as tr
from kneectl.control.feasibility import Admission, admit_gait
from kneectl.control.metrics import rms, torque_hf_rms_nm
from kneectl.jit import njit
from kneectl.plant import (
    K_COULOMB,
    K_INERTIA,
    advance,
    describe_plant,
    plant_vector,
    required_torque_nm,
)

__all__ = [
    "CSV_COLUMNS",
    "PAPER_ADAPTATION_GAIN",
    "PAPER_SIGMA_MODIFICATION",
    "InadmissibleGaitError",
    "PlantOptions",
    "SimulationResult",
    "paper_config",
    "run_simulation",
    "write_csv",
]

# paper section 5.1: "The updating law was chosen as Γ = 0.01 and θ = 0.01"
PAPER_ADAPTATION_GAIN = 0.01
PAPER_SIGMA_MODIFICATION = 0.01

CSV_COLUMNS = (
    "t_s",
    "desired_deg",
    "actual_deg",
    "error_deg",
    "desired_velocity_dps",
    "velocity_dps",
    "z2_rad_s",
    "torque_nm",
    "f_hat_nm",
    "f_true_nm",
    "w_norm",
    "saturated",
    "slew_limited",
)
_DEGREE_COLUMNS = (1, 2, 3, 4, 5)


@dataclass(frozen=True)
class PlantOptions:
    """How close to the real axis the simulated plant is. The default is firmware_sim's."""

    drive_train: bool = True  # reflected rotor inertia and gear friction
    delay_cycles: int = 1  # periods between a torque's computation and its effect
    quantised: bool = True  # sensor counts and whole motor rpm, as the bus carries them
    sensor_noise_deg: float | None = None  # Gaussian angle noise; None: config sensor.noise_deg
    inertia_scale: float = 1.0  # the true plant's inertia times this (robustness runs)
    coulomb_scale: float = 1.0  # the gear's Coulomb friction times this

    @classmethod
    def ideal(cls) -> PlantOptions:
        """The paper's plant: no drive train, no delay, exact readings."""
        return cls(drive_train=False, delay_cycles=0, quantised=False, sensor_noise_deg=0.0)

    def __post_init__(self) -> None:
        if self.delay_cycles < 0:
            raise ValueError(f"delay_cycles must be 0 or more, got {self.delay_cycles}")
        if not (self.inertia_scale > 0.0 and self.coulomb_scale >= 0.0):
            raise ValueError("inertia_scale must be positive and coulomb_scale not negative")


class InadmissibleGaitError(ValueError):
    """The daemon would refuse this gait; ``admission.reason`` says why."""

    def __init__(self, admission: Admission) -> None:
        self.admission = admission
        super().__init__(f"{admission.reason} (--force runs it anyway, for research)")


@dataclass(frozen=True)
class SimulationResult:
    cycle_s: float
    cycles: int
    speed_kph: float
    subject: str
    rbf_enabled: bool
    torque_limit_nm: float
    period_s: float
    plant: PlantOptions
    sensor_noise_deg: float
    admission: Admission
    forced: bool
    adaptation_gain: float
    sigma_modification: float
    data: np.ndarray  # (samples, len(CSV_COLUMNS)), columns as CSV_COLUMNS

    def column(self, name: str) -> np.ndarray:
        return self.data[:, CSV_COLUMNS.index(name)]

    def cycle_index(self) -> np.ndarray:
        """The gait cycle (0-based) each sample belongs to."""
        index = np.floor(self.column("t_s") / self.cycle_s + 1e-9).astype(int)
        clipped: np.ndarray = np.minimum(index, self.cycles - 1)
        return clipped

    def summary(self) -> dict[str, Any]:
        """The run's figures. Those "after the first cycle" are None for a one-cycle run."""
        error = self.column("error_deg")
        torque = self.column("torque_nm")
        saturated = self.column("saturated")
        cycle = self.cycle_index()
        after = cycle >= 1
        last = cycle == self.cycles - 1

        def after_first(values: np.ndarray, reduce: Any) -> float | None:
            return float(reduce(values[after])) if after.any() else None

        per_cycle = [cycle == c for c in range(self.cycles)]
        f_true = self.column("f_true_nm")[last]
        f_hat = self.column("f_hat_nm")[last]
        residual = rms(f_hat - f_true) / rms(f_true) if self.rbf_enabled else None
        a = self.admission
        return {
            "cycles": self.cycles,
            "samples": len(error),
            "speed_kph": self.speed_kph,
            "cycle_s": round(self.cycle_s, 6),
            "subject": self.subject,
            "rbf": self.rbf_enabled,
            "adaptation_gain": self.adaptation_gain,
            "sigma_modification": self.sigma_modification,
            "plant": {**asdict(self.plant), "sensor_noise_deg": self.sensor_noise_deg},
            "feasibility": {
                "admissible": a.admissible,
                "forced": self.forced,
                "reason": a.reason,
                "predicted_peak_torque_nm": round(a.load.peak_torque_nm, 3),
                "predicted_peak_velocity_dps": round(a.load.peak_velocity_dps, 3),
                "highest_admissible_speed_kph": a.highest_admissible_speed_kph,
            },
            "max_abs_error_deg_after_first_cycle": after_first(np.abs(error), np.max),
            "rms_error_deg_after_first_cycle": after_first(error, rms),
            "max_abs_error_deg_last_cycle": float(np.max(np.abs(error[last]))),
            "per_cycle_max_abs_error_deg": [float(np.max(np.abs(error[m]))) for m in per_cycle],
            "per_cycle_rms_error_deg": [rms(error[m]) for m in per_cycle],
            "per_cycle_w_norm": [float(self.column("w_norm")[m][-1]) for m in per_cycle],
            "f_residual_rms_ratio_last_cycle": residual,
            "torque_hf_rms_nm_after_first_cycle": (
                torque_hf_rms_nm(torque, self.period_s, keep=after) if after.any() else None
            ),
            "max_abs_torque_nm": float(np.max(np.abs(torque))),
            "max_abs_torque_nm_after_first_cycle": after_first(np.abs(torque), np.max),
            # the largest change of the torque from one period to the next (the slew limit's
            # measure), over the periods after the first cycle
            "max_torque_step_nm_after_first_cycle": (
                float(np.max(np.abs(np.diff(torque))[after[1:]])) if after.any() else None
            ),
            "torque_limit_nm": self.torque_limit_nm,
            "saturated_samples": int(np.sum(saturated)),
            "saturated_samples_after_first_cycle": int(np.sum(saturated[after])),
            "slew_limited_samples_after_first_cycle": int(
                np.sum(self.column("slew_limited")[after])
            ),
            "final_w_norm": float(self.column("w_norm")[-1]),
        }


def paper_config(cfg: Config) -> Config:
    """``cfg`` with the paper's update-law values (section 5.1): Γ = 0.01, θ = 0.01."""
    return replace(
        cfg,
        controller=replace(
            cfg.controller,
            adaptation_gain=PAPER_ADAPTATION_GAIN,
            sigma_modification=PAPER_SIGMA_MODIFICATION,
        ),
    )


def _wearer(cfg: Config, subject: str) -> WearerConfig:
    """The simulated subject as the daemon's ``wearer`` section would name it."""
    if subject == "none":
        return replace(cfg.wearer, worn=False)
    person = cfg.plant.subjects[subject]
    return WearerConfig(worn=True, height_m=person.height_m, mass_kg=person.mass_kg)


def run_simulation(
    cfg: Config,
    *,
    cycles: int | None = None,
    speed_kph: float | None = None,
    subject: str | None = None,
    rbf_enabled: bool | None = None,
    plant: PlantOptions | None = None,
    force: bool = False,
    seed: int = 0,
) -> SimulationResult:
    """Run the closed loop for ``cycles`` gait cycles; arguments default to the config.

    Raises ValueError for arguments it cannot run, InadmissibleGaitError (a ValueError) for a
    gait the daemon would refuse unless ``force``."""
    sim = cfg.simulation
    options = PlantOptions() if plant is None else plant
    cycles = sim.cycles if cycles is None else cycles
    speed = sim.speed_kph if speed_kph is None else speed_kph
    if cycles < 1:
        raise ValueError(f"cycles must be at least 1, got {cycles}")
    if not speed > 0.0:
        raise ValueError(f"speed must be positive, got {speed:g}")
    who = describe_plant(cfg, subject, options.drive_train).subject
    rotor = options.drive_train and cfg.plant.include_reflected_motor_inertia
    admission = admit_gait(cfg, speed, _wearer(cfg, who), reflected_rotor=rotor)
    if not admission.admissible and not force:
        raise InadmissibleGaitError(admission)

    ctl = K.ControllerArrays(cfg, rbf_enabled=rbf_enabled)
    pp = plant_vector(cfg, who, options.drive_train)
    pp[K_INERTIA] *= options.inertia_scale
    pp[K_COULOMB] *= options.coulomb_scale
    noise_deg = options.sensor_noise_deg
    if noise_deg is None:
        noise_deg = cfg.sensor.noise_deg
    if noise_deg < 0.0:
        raise ValueError(f"sensor noise must be 0 or more, got {noise_deg:g}")

    period_s = cfg.loop.period_s
    cycle_s = tr.gait_cycle_s(cfg.trajectory.gait, speed)
    traj = tr.new_trajectory()
    tr.set_gait(traj, tr.gait_shape(cfg.trajectory.gait), 0.0, cycle_s)
    n = round(cycles * cycle_s / period_s)
    angle_q = 2.0 * math.pi / cfg.sensor.resolution_counts_per_turn if options.quantised else 0.0
    velocity_q = 2.0 * math.pi / 60.0 / cfg.drive.gear_ratio if options.quantised else 0.0
    data = np.empty((n, len(CSV_COLUMNS)))
    _closed_loop(
        ctl.p,
        traj,
        ctl.inputs,
        ctl.state,
        ctl.w,
        ctl.basis,
        ctl.out,
        pp,
        math.radians(sim.initial_angle_deg),
        period_s,
        sim.substeps_per_period,
        options.delay_cycles,
        angle_q,
        velocity_q,
        math.radians(noise_deg),
        seed,
        data,
    )
    for col in _DEGREE_COLUMNS:
        data[:, col] = np.degrees(data[:, col])
    return SimulationResult(
        cycle_s=cycle_s,
        cycles=cycles,
        speed_kph=speed,
        subject=who,
        rbf_enabled=bool(ctl.p[K.P_RBF_ON]),
        torque_limit_nm=cfg.limits.torque_max_nm,
        period_s=period_s,
        plant=options,
        sensor_noise_deg=noise_deg,
        admission=admission,
        forced=force and not admission.admissible,
        adaptation_gain=cfg.controller.adaptation_gain,
        sigma_modification=cfg.controller.sigma_modification,
        data=data,
    )


# Not cached: numba's cache of a function does not notice a change in the functions it calls
# (control_step, advance) in other modules, and a simulation of a kernel edit would run the
# old kernel. Compiling it costs about a second, once a process (the kernel and the plant
# come from their own caches).
@njit(cache=False, nogil=True)
def _closed_loop(  # pragma: no cover - jitted; its results are the tests' subject
    p: np.ndarray,
    traj: np.ndarray,
    inputs: np.ndarray,
    cstate: np.ndarray,
    w: np.ndarray,
    basis: np.ndarray,
    out: np.ndarray,
    pp: np.ndarray,
    initial_angle_rad: float,
    period_s: float,
    substeps: int,
    delay_cycles: int,
    angle_quantum_rad: float,
    velocity_quantum_rad_s: float,
    noise_rad: float,
    seed: int,
    data: np.ndarray,
) -> None:
    """Controller and plant, one row of ``data`` per controller step (angles in rad).

    The true model error (the column f_true_nm) is what f̂ would have to be for eq. 26 to
    hold exactly in this step: the torque the plant needs for the acceleration ẋ2d the
    controller asks, minus the nominal part of eq. 27, M̂ ẋ2d + Ĝ sin x1."""
    np.random.seed(seed)
    state = np.array([initial_angle_rad, 0.0])
    pending = np.zeros(delay_cycles + 1)  # torques on their way to the plant
    step_s = period_s / substeps
    m_hat = p[K.P_M_HAT]
    g_hat = p[K.P_G_HAT]
    for k in range(data.shape[0]):
        t = k * period_s
        x1 = state[0]
        x2 = state[1]
        angle = x1
        if noise_rad > 0.0:
            angle += noise_rad * np.random.standard_normal()
        velocity = x2
        if angle_quantum_rad > 0.0:  # the sensor's counts (it floors), the drive's rpm
            angle = math.floor(angle / angle_quantum_rad) * angle_quantum_rad
            velocity = math.floor(velocity / velocity_quantum_rad_s + 0.5) * velocity_quantum_rad_s
        inputs[K.I_TIME_S] = t
        inputs[K.I_ANGLE_RAD] = angle
        inputs[K.I_VELOCITY_RAD_S] = velocity
        K.control_step(p, traj, inputs, cstate, w, basis, out)
        u = out[K.O_U]
        dx2d = out[K.O_DX2D]
        row = data[k]
        row[0] = t
        row[1] = out[K.O_X1D]
        row[2] = x1
        row[3] = x1 - out[K.O_X1D]
        row[4] = out[K.O_DX1D]
        row[5] = x2
        row[6] = out[K.O_Z2]
        row[7] = u
        row[8] = out[K.O_F_HAT]
        row[9] = required_torque_nm(pp, x1, x2, dx2d) - m_hat * dx2d - g_hat * math.sin(angle)
        row[10] = out[K.O_W_NORM]
        row[11] = out[K.O_SATURATED]
        row[12] = out[K.O_SLEW_LIMITED]
        pending[k % (delay_cycles + 1)] = u
        applied = pending[(k + 1) % (delay_cycles + 1)]
        advance(pp, state, applied, step_s, substeps)


def write_csv(result: SimulationResult, path: Path) -> None:
    """Every sample, one row each, columns as CSV_COLUMNS (numpy and pandas read it)."""
    with path.open("w", newline="", encoding="utf-8") as fh:
        writer = csv.writer(fh)
        writer.writerow(CSV_COLUMNS)
        for row in result.data:
            writer.writerow([f"{v:.9g}" for v in row])

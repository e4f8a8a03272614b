"""The safety table of BRIEF §4: fault codes, what they mean, and the per-cycle checks.

Every violation puts the daemon in FAULT (latched, cleared only by ``reset``): the cycle
commands a quick stop, then disables the drive's voltage (torque off). The fault carries a
code, the measured value and, for drive and sensor faults, the device's error code.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import IntEnum

import numpy as np
from numba import njit

from kneectl.bus.emcy import describe_error_code
from kneectl.daemon import layout as L

__all__ = ["FAULTS", "FAULT_TABLE", "REASON_KEYS", "Fault", "check_motion", "describe_fault"]


class Fault(IntEnum):
    """Fault codes; a fault's reason key is its name in lower case."""

    NONE = 0
    ANGLE_LIMIT = 1
    VELOCITY_LIMIT = 2
    ENCODER_DISAGREEMENT = 3
    DRIVE_PDO_MISSING = 4
    SENSOR_PDO_MISSING = 5
    DRIVE_FAULT = 6
    DRIVE_EMCY = 7
    SENSOR_EMCY = 8
    DRIVE_HEARTBEAT_LOST = 9
    SENSOR_HEARTBEAT_LOST = 10
    TRACKING_ERROR = 11
    LOOP_OVERRUNS = 12
    DRIVE_STATE_TIMEOUT = 13
    DRIVE_NMT_STATE = 14
    SENSOR_NMT_STATE = 15
    BUS_SEND_FAILED = 16
    DRIVE_LEFT_OPERATION = 17


@dataclass(frozen=True, slots=True)
class FaultRow:
    fault: Fault
    text: str  # what the status and the log say
    unit: str  # of the value the fault carries
    config_key: str = ""  # the configured limit, if one

    @property
    def reason(self) -> str:
        return self.fault.name.lower()


# The one table of faults; the maps below are derived from it.
FAULT_TABLE = (
    FaultRow(
        Fault.ANGLE_LIMIT, "joint angle outside the hard limits", "deg", "limits.angle_min/max_deg"
    ),
    FaultRow(
        Fault.VELOCITY_LIMIT, "joint velocity above the limit", "deg/s", "limits.velocity_max_dps"
    ),
    FaultRow(
        Fault.ENCODER_DISAGREEMENT,
        "angle sensor and motor encoder disagree",
        "deg",
        "limits.encoder_disagreement_deg",
    ),
    FaultRow(Fault.DRIVE_PDO_MISSING, "drive PDO missing", "cycles", "limits.pdo_missing_cycles"),
    FaultRow(
        Fault.SENSOR_PDO_MISSING, "angle sensor PDO missing", "cycles", "limits.pdo_missing_cycles"
    ),
    FaultRow(Fault.DRIVE_FAULT, "drive reports a fault (statusword)", "statusword"),
    FaultRow(Fault.DRIVE_EMCY, "drive emergency message", "error code"),
    FaultRow(Fault.SENSOR_EMCY, "angle sensor emergency message", "error code"),
    FaultRow(
        Fault.DRIVE_HEARTBEAT_LOST,
        "drive heartbeat lost",
        "ms since the last",
        "limits.heartbeat_lost_periods",
    ),
    FaultRow(
        Fault.SENSOR_HEARTBEAT_LOST,
        "angle sensor heartbeat lost",
        "ms since the last",
        "limits.heartbeat_lost_periods",
    ),
    FaultRow(
        Fault.TRACKING_ERROR,
        "tracking error too large (controller divergence)",
        "deg",
        "limits.tracking_error_deg",
    ),
    FaultRow(
        Fault.LOOP_OVERRUNS,
        "control loop overran its period",
        "cycles in a row",
        "limits.overruns_in_row",
    ),
    FaultRow(Fault.DRIVE_STATE_TIMEOUT, "drive did not follow the CiA 402 command", "statusword"),
    FaultRow(Fault.DRIVE_NMT_STATE, "drive left NMT operational", "heartbeat state"),
    FaultRow(Fault.SENSOR_NMT_STATE, "angle sensor left NMT operational", "heartbeat state"),
    FaultRow(Fault.BUS_SEND_FAILED, "sending on the bus failed", "frames"),
    FaultRow(
        Fault.DRIVE_LEFT_OPERATION, "drive left OPERATION ENABLED on its own", "statusword"
    ),
)
FAULT_ROWS = {row.fault: row for row in FAULT_TABLE}
# code -> (reason, unit of the value, configured limit's name)
FAULTS: dict[int, tuple[str, str, str]] = {
    row.fault: (row.text, row.unit, row.config_key) for row in FAULT_TABLE
}
REASON_KEYS: dict[int, str] = {row.fault: row.reason for row in FAULT_TABLE}


def describe_fault(code: int, value: float, error_code: int) -> dict[str, object]:
    """The fault as the status reply and the log show it."""
    reason, unit, limit = FAULTS.get(code, ("unknown fault", "", ""))
    text = reason
    if code in (Fault.DRIVE_EMCY, Fault.SENSOR_EMCY, Fault.DRIVE_FAULT) and error_code:
        text = f"{reason}: {describe_error_code(error_code)}"
    elif unit and unit not in ("error code", "statusword", "heartbeat state"):
        text = f"{reason} ({value:.6g} {unit})"
    elif unit == "statusword":
        text = f"{reason} (statusword 0x{int(value):04X})"
    elif unit == "heartbeat state":
        text = f"{reason} (state 0x{int(value):02X})"
    return {
        "reason": REASON_KEYS.get(code, f"fault_{code}"),
        "text": text,
        "value": value,
        "unit": unit,
        "limit": limit or None,
        "code": (f"0x{error_code:04X}" if error_code else None),
    }


@njit(cache=True, nogil=True)
def check_motion(  # pragma: no cover - jitted, tested through its Python twin
    lp: np.ndarray, angle_rad: float, velocity_rad_s: float, disagreement_rad: float
) -> tuple[int, float]:
    """(fault code, value in the fault's unit) of the first motion check that fails."""
    if angle_rad < lp[L.LP_ANGLE_MIN_RAD] or angle_rad > lp[L.LP_ANGLE_MAX_RAD]:
        return Fault.ANGLE_LIMIT, math.degrees(angle_rad)
    if abs(velocity_rad_s) > lp[L.LP_VELOCITY_MAX_RAD_S]:
        return Fault.VELOCITY_LIMIT, math.degrees(velocity_rad_s)
    if disagreement_rad > lp[L.LP_DISAGREEMENT_RAD]:
        return Fault.ENCODER_DISAGREEMENT, math.degrees(disagreement_rad)
    return Fault.NONE, 0.0

"""The CiA 402 power drive state machine (IEC 61800-7-201, figure "state machine"), pure.

States and transitions 0-16; the controlword is decoded as CiA 402 table 5 says (bits 7, 3,
2, 1, 0) into one command, and the table ``NEXT[state, command]`` says where it leads; fault
reset acts on the rising edge of bit 7. What the drive does in each state (torque or
braking) is the drive's business (``drive.py``); this module only says which state it is in,
how it reports it (statusword) and what kind of output the state allows.

The machine is a one-element record array (``layout.MACHINE_DT``) and jitted functions on
it, so the compiled cycle runs exactly this code; :class:`Cia402` is the same machine for
Python (the tests, the monitor).
"""

from __future__ import annotations

import enum

import numpy as np

from firmware_sim.layout import MACHINE_DT, cyclic

__all__ = [
    "CW_DISABLE_VOLTAGE",
    "CW_ENABLE_OPERATION",
    "CW_FAULT_RESET",
    "CW_QUICK_STOP",
    "CW_SHUTDOWN",
    "CW_SWITCH_ON",
    "Cia402",
    "Output",
    "State",
    "decode_statusword",
]

CW_SHUTDOWN = 0x0006
CW_SWITCH_ON = 0x0007
CW_ENABLE_OPERATION = 0x000F
CW_DISABLE_VOLTAGE = 0x0000
CW_QUICK_STOP = 0x0002
CW_FAULT_RESET = 0x0080

SW_VOLTAGE_ENABLED = 1 << 4
SW_QUICK_STOP = 1 << 5  # low-active: 0 while a quick stop is active
SW_REMOTE = 1 << 9
SW_INTERNAL_LIMIT = 1 << 11
SW_FOLLOWS_COMMAND = 1 << 12  # CST: the drive follows the target torque


class State(enum.Enum):
    NOT_READY_TO_SWITCH_ON = "NOT READY TO SWITCH ON"
    SWITCH_ON_DISABLED = "SWITCH ON DISABLED"
    READY_TO_SWITCH_ON = "READY TO SWITCH ON"
    SWITCHED_ON = "SWITCHED ON"
    OPERATION_ENABLED = "OPERATION ENABLED"
    QUICK_STOP_ACTIVE = "QUICK STOP ACTIVE"
    FAULT_REACTION_ACTIVE = "FAULT REACTION ACTIVE"
    FAULT = "FAULT"


STATES = tuple(State)  # the state's code in the machine array is its position here
NOT_READY, DISABLED, READY, SWITCHED_ON, ENABLED, QUICK_STOP, FAULT_REACTION, FAULT = range(8)


class Output(enum.Enum):
    """What the power stage does in a state."""

    OFF = 0  # no torque
    COMMAND = 1  # the target torque (operation enabled)
    QUICK_STOP = 2  # braking as 0x605A says
    FAULT_REACTION = 3  # braking as 0x605E says, or off


OUT_OFF, OUT_COMMAND, OUT_QUICK_STOP, OUT_FAULT_REACTION = (o.value for o in Output)

# statusword bits 0-3, 5, 6 of each state (the values of BRIEF section 3), by state code
STATE_BITS = np.array([0x0000, 0x0040, 0x0021, 0x0023, 0x0027, 0x0007, 0x000F, 0x0008], np.int64)
OUTPUT = np.array(
    [OUT_OFF, OUT_OFF, OUT_OFF, OUT_OFF, OUT_COMMAND, OUT_QUICK_STOP, OUT_FAULT_REACTION, OUT_OFF],
    np.int64,
)
QUICK_STOP_BIT_CLEAR = np.array([1, 0, 0, 0, 0, 1, 0, 1], np.int64)

# (mask, value) as CiA 402 table 30 decodes them
_DECODE = (
    (0x4F, 0x00, State.NOT_READY_TO_SWITCH_ON),
    (0x4F, 0x40, State.SWITCH_ON_DISABLED),
    (0x6F, 0x21, State.READY_TO_SWITCH_ON),
    (0x6F, 0x23, State.SWITCHED_ON),
    (0x6F, 0x27, State.OPERATION_ENABLED),
    (0x6F, 0x07, State.QUICK_STOP_ACTIVE),
    (0x4F, 0x0F, State.FAULT_REACTION_ACTIVE),
    (0x4F, 0x08, State.FAULT),
)


def decode_statusword(statusword: int) -> State | None:
    for mask, value, state in _DECODE:
        if statusword & mask == value:
            return state
    return None


# commands of CiA 402 table 5 (bit 7 clear), by what bits 0-3 say
C_NONE, C_DISABLE_VOLTAGE, C_QUICK_STOP, C_SHUTDOWN, C_SWITCH_ON, C_ENABLE = range(6)
COMMANDS = 6
STAY = -1  # the command does not apply in this state
T_QUICK_STOP = -2  # transition 11: QUICK STOP ACTIVE, or at once disabled (0x605A = 0)
T_RESUME = -3  # transition 16: back to OPERATION ENABLED if 0x605A keeps the quick stop

# NEXT[state, command] (CiA 402 figure 24, transition numbers in the comments)
NEXT = np.full((len(STATES), COMMANDS), STAY, np.int64)
NEXT[DISABLED, C_SHUTDOWN] = READY  # 2
NEXT[READY, C_DISABLE_VOLTAGE] = DISABLED  # 7
NEXT[READY, C_QUICK_STOP] = DISABLED  # 7
NEXT[READY, C_SWITCH_ON] = SWITCHED_ON  # 3
NEXT[READY, C_ENABLE] = ENABLED  # 3 + 4
NEXT[SWITCHED_ON, C_DISABLE_VOLTAGE] = DISABLED  # 10
NEXT[SWITCHED_ON, C_QUICK_STOP] = DISABLED  # 10
NEXT[SWITCHED_ON, C_SHUTDOWN] = READY  # 6
NEXT[SWITCHED_ON, C_ENABLE] = ENABLED  # 4
NEXT[ENABLED, C_DISABLE_VOLTAGE] = DISABLED  # 9
NEXT[ENABLED, C_QUICK_STOP] = T_QUICK_STOP  # 11
NEXT[ENABLED, C_SHUTDOWN] = READY  # 8
NEXT[ENABLED, C_SWITCH_ON] = SWITCHED_ON  # 5
NEXT[QUICK_STOP, C_DISABLE_VOLTAGE] = DISABLED  # 12
NEXT[QUICK_STOP, C_ENABLE] = T_RESUME  # 16

QUICK_STOP_TO_DISABLED_MAX = 4  # 0x605A 0-4 end the quick stop in SWITCH ON DISABLED


@cyclic
def decode_command(cw: int) -> int:  # pragma: no cover - jitted
    """The command of a controlword with bit 7 clear (CiA 402 table 5)."""
    if not cw & 0x02:
        return C_DISABLE_VOLTAGE
    if not cw & 0x04:
        return C_QUICK_STOP
    if not cw & 0x01:
        return C_SHUTDOWN
    if not cw & 0x08:
        return C_SWITCH_ON
    return C_ENABLE


@cyclic
def output(m: np.ndarray) -> int:  # pragma: no cover - jitted
    return int(OUTPUT[m[0].state])


@cyclic
def statusword(
    m: np.ndarray, voltage_enabled: bool, internal_limit: bool
) -> int:  # pragma: no cover - jitted
    state = m[0].state
    sw = STATE_BITS[state] | SW_REMOTE
    if not QUICK_STOP_BIT_CLEAR[state]:
        sw |= SW_QUICK_STOP
    if voltage_enabled:
        sw |= SW_VOLTAGE_ENABLED
    if internal_limit:
        sw |= SW_INTERNAL_LIMIT
    if state == ENABLED:
        sw |= SW_FOLLOWS_COMMAND
    return int(sw)


@cyclic
def power_up(m: np.ndarray) -> None:  # pragma: no cover - jitted
    """Transitions 0 and 1: initialisation done, SWITCH ON DISABLED."""
    m[0].state = DISABLED
    m[0].error_code = 0
    m[0].previous_controlword = 0


@cyclic
def fault(m: np.ndarray, error_code: int) -> bool:  # pragma: no cover - jitted
    """Transition 13. True if this fault started a fault reaction (not already faulted)."""
    if m[0].state == FAULT or m[0].state == FAULT_REACTION:
        return False
    m[0].state = FAULT_REACTION
    m[0].error_code = error_code
    return True


@cyclic
def quick_stop(m: np.ndarray, quick_stop_option: int) -> None:  # pragma: no cover - jitted
    """Transition 11 (from OPERATION ENABLED only); option 0 disables at once (11 + 12)."""
    if m[0].state != ENABLED:
        return
    m[0].state = DISABLED if quick_stop_option == 0 else QUICK_STOP


@cyclic
def disable_voltage(m: np.ndarray) -> None:  # pragma: no cover - jitted
    """The effect of a disable-voltage command, from any state that has one."""
    state = m[0].state
    if state in (READY, SWITCHED_ON, ENABLED, QUICK_STOP):
        m[0].state = DISABLED


@cyclic
def controlword(
    m: np.ndarray, cw: int, quick_stop_option: int, fault_persists: bool
) -> None:  # pragma: no cover - jitted
    """Apply a controlword (from RPDO or SDO)."""
    rising_reset = (cw & CW_FAULT_RESET) != 0 and (m[0].previous_controlword & CW_FAULT_RESET) == 0
    m[0].previous_controlword = cw
    state = m[0].state
    if state == FAULT:
        if rising_reset and not fault_persists:  # transition 15
            m[0].state = DISABLED
            m[0].error_code = 0
        return
    if cw & CW_FAULT_RESET:
        return  # bit 7 set outside FAULT: no command matches (CiA 402 table 5)
    target = NEXT[state, decode_command(cw)]
    if target == T_QUICK_STOP:
        quick_stop(m, quick_stop_option)
    elif target == T_RESUME:
        if not 0 <= quick_stop_option <= QUICK_STOP_TO_DISABLED_MAX:
            m[0].state = ENABLED
    elif target != STAY:
        m[0].state = target


@cyclic
def tick(
    m: np.ndarray, standstill: bool, quick_stop_option: int, fault_reaction_option: int
) -> None:  # pragma: no cover - jitted
    """Automatic transitions: 12 (quick stop done), 14 (fault reaction done)."""
    state = m[0].state
    if state == QUICK_STOP:
        if 0 <= quick_stop_option <= QUICK_STOP_TO_DISABLED_MAX and standstill:
            m[0].state = DISABLED
    elif state == FAULT_REACTION and (fault_reaction_option == 0 or standstill):
        m[0].state = FAULT


class Cia402:
    """One axis' state machine for Python, on its own machine array. ``quick_stop_option``
    is 0x605A, ``fault_reaction_option`` 0x605E (both read when needed, so SDO writes take
    effect at once)."""

    def __init__(self, machine: np.ndarray | None = None) -> None:
        self.m = np.zeros(1, MACHINE_DT) if machine is None else machine

    @property
    def state(self) -> State:
        return STATES[int(self.m[0]["state"])]

    @state.setter
    def state(self, state: State) -> None:
        self.m[0]["state"] = STATES.index(state)

    @property
    def error_code(self) -> int:
        return int(self.m[0]["error_code"])

    @property
    def output(self) -> Output:
        return Output(output(self.m))

    def statusword(self, *, voltage_enabled: bool, internal_limit: bool) -> int:
        return int(statusword(self.m, voltage_enabled, internal_limit))

    def power_up(self) -> None:
        power_up(self.m)

    def fault(self, error_code: int) -> bool:
        return bool(fault(self.m, error_code))

    def controlword(self, cw: int, quick_stop_option: int, fault_persists: bool) -> None:
        controlword(self.m, cw, quick_stop_option, fault_persists)

    def quick_stop(self, quick_stop_option: int) -> None:
        quick_stop(self.m, quick_stop_option)

    def disable_voltage(self) -> None:
        disable_voltage(self.m)

    def tick(self, *, standstill: bool, quick_stop_option: int, fault_reaction_option: int) -> None:
        tick(self.m, standstill, quick_stop_option, fault_reaction_option)

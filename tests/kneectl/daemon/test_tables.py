"""The daemon's tables, each written once: commands × allowed states, faults; and the maps
the Python side derives from them."""

from __future__ import annotations

from kneectl.daemon import layout, protocol, safety
from kneectl.daemon.layout import ALLOWED_IN, ALLOWED_MASKS, SOCKET_COMMANDS, Command, State
from kneectl.daemon.safety import FAULT_TABLE, Fault


def test_every_fault_has_one_row_and_its_reason_is_its_name() -> None:
    assert [row.fault for row in FAULT_TABLE] == [f for f in Fault if f != Fault.NONE]
    assert safety.REASON_KEYS[Fault.DRIVE_EMCY] == "drive_emcy"
    assert len(set(safety.REASON_KEYS.values())) == len(FAULT_TABLE)
    assert all(row.text and row.unit for row in FAULT_TABLE)
    assert all(not row.config_key or row.config_key.startswith("limits.") for row in FAULT_TABLE)


def test_the_socket_takes_every_command_of_the_table_but_the_daemons_own() -> None:
    assert set(protocol.COMMANDS) == {*protocol.QUERIES, *SOCKET_COMMANDS}
    assert "shutdown" not in SOCKET_COMMANDS and "restore_fault" not in SOCKET_COMMANDS
    assert set(ALLOWED_IN) == {c for c in Command if c != Command.NONE}


def test_the_cycles_masks_are_the_table() -> None:
    for command in Command:
        allowed = {s for s in State if (int(ALLOWED_MASKS[command]) >> s) & 1}
        assert allowed == set(ALLOWED_IN.get(command, ())), command


def test_state_and_motion_names() -> None:
    assert layout.STATE_NAMES[State.SHUTTING_DOWN] == "SHUTTING_DOWN"
    assert layout.MOTION_NAMES == {0: None, 1: "jog", 2: "approach", 3: "gait"}

"""`kneectl doctor`'s SocketCAN lines from `ip -details -statistics -json link show` (no CAN
here: the JSON is what iproute2 prints for a can and a vcan interface); the config line;
which cycle `kneectl run` would run."""

from __future__ import annotations

import copy
import json
from pathlib import Path
from typing import Any

import pytest

from kneectl.daemon import aot
from kneectl.doctor import can_link_checks, cycle_build_check, write_offset

CAN0: dict[str, Any] = {
    "ifname": "can0",
    "flags": ["NOARP", "UP", "LOWER_UP", "ECHO"],
    "operstate": "UP",
    "txqlen": 10,
    "linkinfo": {
        "info_kind": "can",
        "info_data": {
            "state": "ERROR-ACTIVE",
            "berr_counter": {"tx": 0, "rx": 0},
            "restart_ms": 100,
            "bittiming": {"bitrate": 1000000, "sample_point": "0.875"},
        },
    },
    "stats64": {"rx": {"bytes": 10, "packets": 1, "errors": 0}, "tx": {"errors": 0}},
}


def verdicts(link: dict[str, Any] | None, bitrate: int = 1_000_000) -> dict[str, bool]:
    return {c.name: c.ok for c in can_link_checks(link, "can0", bitrate)}


def test_a_healthy_can0_passes_every_line() -> None:
    assert verdicts(CAN0) == {
        "interface": True,
        "bit rate": True,
        "error state": True,
        "error counters": True,
        "send queue": True,
    }


def test_each_fault_fails_its_line_with_advice() -> None:
    def broken(name: str) -> dict[str, Any]:
        link = copy.deepcopy(CAN0)
        data = link["linkinfo"]["info_data"]
        if name == "interface":
            link.update(flags=["NOARP", "ECHO"], operstate="DOWN")
        elif name == "bit rate":
            data["bittiming"]["bitrate"] = 500000
        elif name == "error state":
            data["state"] = "BUS-OFF"
        elif name == "error counters":
            link["stats64"]["tx"]["errors"] = 3
        else:
            link["txqlen"] = 1000
        return link

    for name in ("interface", "bit rate", "error state", "error counters", "send queue"):
        link = broken(name)
        checks = {c.name: c for c in can_link_checks(link, "can0", 1_000_000)}
        failed = [n for n, c in checks.items() if not c.ok]
        assert failed == [name], (name, failed)
        assert checks[name].advice and "→" in checks[name].line()
    passive = copy.deepcopy(CAN0)
    passive["linkinfo"]["info_data"]["state"] = "ERROR-PASSIVE"
    assert not verdicts(passive)["error state"]


def test_vcan_has_no_bit_rate_and_a_missing_interface_says_so() -> None:
    vcan = {
        "ifname": "vcan0",
        "flags": ["NOARP", "UP", "LOWER_UP"],
        "operstate": "UNKNOWN",
        "txqlen": 10,
        "linkinfo": {"info_kind": "vcan"},
    }
    assert all(verdicts(vcan).values())
    (missing,) = can_link_checks(None, "can0", 1_000_000)
    assert not missing.ok and "does not exist" in missing.detail


def test_write_offset_keeps_comments_and_writes_a_backup(tmp_path: Path) -> None:
    shipped = (Path(__file__).resolve().parents[2] / "etc" / "kneectl.yaml").read_text()
    target = tmp_path / "kneectl.yaml"
    target.write_text(shipped)
    backup = write_offset(target, -3.21)
    assert backup.read_text() == shipped
    new = target.read_text().splitlines()
    diff = [(a, b) for a, b in zip(shipped.splitlines(), new, strict=True) if a != b]
    assert len(diff) == 1 and "mounting_offset_deg: -3.2100" in diff[0][1]
    assert diff[0][0].split("#")[1:] == diff[0][1].split("#")[1:]  # its comment kept


def test_write_offset_keeps_the_lines_comment(tmp_path: Path) -> None:
    shipped = (Path(__file__).resolve().parents[2] / "etc" / "kneectl.yaml").read_text()
    text = shipped.replace(
        "  mounting_offset_deg: 0.0", "  mounting_offset_deg: 1.5   # measured 2026-01-02"
    )
    target = tmp_path / "kneectl.yaml"
    target.write_text(text)
    write_offset(target, 2.0)
    assert "  mounting_offset_deg: 2.0000   # measured 2026-01-02\n" in target.read_text()


def test_the_cycle_line_names_the_build_or_why_numbas(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv(aot.ENV_DIR, str(tmp_path))
    none = cycle_build_check()
    assert none.ok and none.detail.startswith(f"numba's (no ahead-of-time build in {tmp_path};")
    aot.extension_path(tmp_path).write_bytes(b"")
    aot.manifest_path(tmp_path).write_text(json.dumps({"runtime": aot._runtime(), "layout": {}}))
    built = cycle_build_check()
    assert built.ok and built.detail == f"the ahead-of-time build {aot.extension_path(tmp_path)}"

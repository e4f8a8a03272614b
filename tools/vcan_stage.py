#!/usr/bin/env python3
"""What tools/test-vcan prints from its runs (stdlib only).

    python tools/vcan_stage.py junit REPORT.xml... [--gait]
    python tools/vcan_stage.py timing GUEST.json HOST.json --loads "L1" "L2"

``junit``: one line, ``N tests ran on socketcan:vcan0: P passed, S skipped, F failed, E
errors``, from pytest's JUnit reports (summed); with ``--gait``, a second line with the
daemon's gait tracking (test_daemon_motion's "max |e| per gait cycle" line, kept in the report by
``-o junit_logging=system-out``). Exit 3 without a readable report, 4 when no test passed.

``timing``: a markdown table of two tools/bench_sim_latency.py --json results (inside UML on
vcan0, here on udp_multicast): SYNC → last TPDO and the echo baselines, median / p99 / max.
"""

from __future__ import annotations

import argparse
import ast
import json
import re
import sys
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Any

GAIT_TEST = "test_five_gait_cycles_track_within_a_degree"
GAIT_LINE = re.compile(r"max \|e\| per gait cycle \(deg\): (\[[^\]]*\])")


def junit(paths: list[Path], gait: bool) -> int:
    roots = []
    for path in paths:
        try:
            roots.append(ET.parse(path).getroot())
        except (OSError, ET.ParseError) as exc:
            print(f"no test report ({exc})")
            return 3
    suites = [s for root in roots for s in root.iter("testsuite")]
    kinds = ("tests", "failures", "errors", "skipped")
    n = {k: sum(int(s.get(k, 0)) for s in suites) for k in kinds}
    passed = n["tests"] - n["failures"] - n["errors"] - n["skipped"]
    print(
        f"{n['tests']} tests ran on socketcan:vcan0: {passed} passed, {n['skipped']} skipped, "
        f"{n['failures']} failed, {n['errors']} errors"
    )
    if gait:
        print(gait_line(roots))
    return 0 if passed > 0 else 4


def gait_line(roots: list[ET.Element]) -> str:
    for case in (c for root in roots for c in root.iter("testcase")):
        if case.get("name") != GAIT_TEST:
            continue
        if case.find("skipped") is not None:
            return "gait tracking on vcan0: the gait test was skipped"
        out = "".join(e.text or "" for e in case.iter("system-out"))
        m = GAIT_LINE.search(out)
        if m is None:
            verdict = "failed" if case.find("failure") is not None else "passed"
            return f"gait tracking on vcan0: no figure (the test {verdict} before printing it)"
        errors = [float(e) for e in ast.literal_eval(m.group(1))]
        after = f"{max(errors[1:]):.3f}°" if len(errors) > 1 else "n/a"
        return (
            f"gait tracking on vcan0: max |e| after cycle 1 {after} (per cycle: "
            + ", ".join(f"{e:.3f}" for e in errors)
            + "°)"
        )
    return "gait tracking on vcan0: the gait test did not run"


ROWS = (
    ("compiled + wire", "**firmware_sim SYNC → last TPDO** (its default: compiled, wire model)"),
    ("compiled", "firmware_sim, compiled, no wire time"),
    ("python path", "firmware_sim before its compiled cycle (Python path)"),
    ("echo", "compiled echo of 3 frames (the floor)"),
)


def _runs(result: dict[str, Any], name: str) -> list[dict[str, Any]]:
    return [r for r in result["runs"] if r["name"] == name]


def _figures(run: dict[str, Any]) -> str:
    return (
        f"{run['median_us']} / {run['p99_us']} / {run['max_us']} "
        f"({run['missing']} of {run['samples']} missing)"
    )


def _cell(runs: list[dict[str, Any]]) -> str:
    """One responder's figures, round by round (a missing answer makes a percentile None)."""
    return "; ".join(_figures(r) for r in runs) if runs else "–"


def timing(guest_path: Path, host_path: Path, loads: list[str]) -> int:
    guest, host = (json.loads(p.read_text()) for p in (guest_path, host_path))
    print(
        f"| µs, median / p99 / max, per round | vcan0 in UML ({guest['machine']['bus']}) "
        "| udp_multicast here |"
    )
    print("|---|---|---|")
    for name, label in ROWS:
        print(f"| {label} | {_cell(_runs(guest, name))} | {_cell(_runs(host, name))} |")
    sdo = [
        _cell([{**r["sdo"], "name": r["name"]} for r in _runs(res, "compiled + wire")])
        for res in (guest, host)
    ]
    print(f"| SDO upload round trip, firmware_sim | {sdo[0]} | {sdo[1]} |")
    for where, res in (("vcan0 in UML", guest), ("udp_multicast here", host)):
        wire = res["verdict"]["wire_time_us"]
        rows = []
        for row in res["verdict"]["rounds"]:
            v = row["compiled + wire"]
            rows.append(
                f"round {row['round']}: no figure (answers missing)"
                if v is None
                else f"round {row['round']}: p99 less the wire time {v['p99_minus_wire_us']} µs "
                f"= {v['vs_echo']}× the echo's, {v['vs_python_path']}× the Python path's "
                f"({'goal met' if v['goal_met'] else 'goal not met'}: ≤ 1.2× and ≤ 1/3)"
            )
        print(f"\n{where} (wire time {wire:.0f} µs): " + "; ".join(rows))
    print(
        f"\n{guest['cycles']} SYNC cycles at {guest['period_s'] * 1e3:g} ms after "
        f"{guest['warmup']} warm-up cycles, each. The host's /proc/loadavg before the UML run: "
        f"{loads[0]}; before the udp run: {loads[1]}. `missing`: no answer within the period "
        "+ 2 ms."
    )
    return 0


def main() -> int:
    p = argparse.ArgumentParser(description=(__doc__ or "").split("\n\n")[0])
    sub = p.add_subparsers(dest="what", required=True)
    j = sub.add_parser("junit")
    j.add_argument("reports", type=Path, nargs="+")
    j.add_argument("--gait", action="store_true")
    t = sub.add_parser("timing")
    t.add_argument("guest", type=Path)
    t.add_argument("host", type=Path)
    t.add_argument("--loads", nargs=2, default=["?", "?"], metavar="LOADAVG")
    args = p.parse_args()
    if args.what == "junit":
        return junit(args.reports, args.gait)
    return timing(args.guest, args.host, args.loads)


if __name__ == "__main__":
    sys.exit(main())

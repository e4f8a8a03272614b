#!/usr/bin/env python3
"""Page faults of the cycle thread: at start-up, and while it runs a gait.

    .venv/bin/python tools/cycle_faults.py [--seconds 20]

The daemon (kneectl.daemon.service.Daemon, in this process, etc/kneectl.yaml with the bench
profile's tolerances, etc/kneectl-bench.yaml) against a firmware_sim process on a fresh
udp_multicast group: READY, enable, a gait at 1 km/h; the cycle thread's minor and major faults
(/proc/self/task/TID/stat) from its start to 1 s into the gait, then over ``--seconds`` of
gait. What the memory locking must give (docs/deployment.md, "Footprint"): none while it
runs. One line on stdout.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tools"))

from bench_loop import firmware_sim  # noqa: E402

from kneectl.bus.spec import BusSpec  # noqa: E402
from kneectl.config import (  # noqa: E402
    BENCH_PROFILE,
    default_config_path,
    edited_yaml,
    parse_config,
    profile_changes,
    replace,
)
from kneectl.daemon.service import Daemon  # noqa: E402
from kneectl.logs import configure_logging  # noqa: E402


def faults(tid: int) -> tuple[int, int]:
    """(minor, major) page faults of one thread of this process so far."""
    fields = Path(f"/proc/self/task/{tid}/stat").read_text().rsplit(")", 1)[1].split()
    return int(fields[7]), int(fields[9])


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=20.0)
    args = parser.parse_args()
    pid = os.getpid() & 0xFFFF
    spec = BusSpec("udp_multicast", f"239.206.{pid >> 8}.{pid & 0xFF}")
    cfg = parse_config(edited_yaml(default_config_path(), profile_changes(BENCH_PROFILE)))
    cfg = replace(cfg, bus=replace(cfg.bus, interface=spec.interface, channel=spec.channel))
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        with (work / "daemon.log").open("w") as log:
            configure_logging(json_lines=True, stream=log)
            daemon = Daemon(
                cfg, spec, str(work / "control.sock"), work / "telemetry", work / "state"
            )
            with firmware_sim(spec, "A", work / "firmware_sim.log"):
                daemon.start()
                assert daemon.loop is not None and daemon.loop._thread is not None
                tid = daemon.loop._thread.native_id
                assert tid is not None

                def call(body: dict[str, Any]) -> dict[str, Any]:
                    reply: dict[str, Any] = json.loads(
                        daemon._handle_line(json.dumps(body).encode())
                    )
                    return reply

                assert call({"cmd": "enable"})["ok"]
                time.sleep(0.5)
                cycles = int(args.seconds / 2.8) + 2
                gait = {"cmd": "gait", "speed_kph": 1.0, "cycles": cycles, "detach": True}
                assert call(gait)["ok"]
                time.sleep(1.0)
                start = faults(tid)
                time.sleep(args.seconds)
                end = faults(tid)
                state = daemon.status()["state"]
                daemon.shutdown()
    print(
        f"cycle thread page faults: start to 1 s into the gait {start[0]} minor, {start[1]} "
        f"major; then in {args.seconds:g} s of gait {end[0] - start[0]} minor, "
        f"{end[1] - start[1]} major; state {state}; load {os.getloadavg()[0]:.2f}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())

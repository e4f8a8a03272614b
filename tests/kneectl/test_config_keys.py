"""Every key of the config does something: for each key, the table below names what reads it,
and changing the key (to another valid value) changes what that consumer makes of it. A key
of the schema without a row fails; keys that did nothing were removed from the schema
(test_config.py: ``test_keys_that_did_nothing_are_gone_from_the_schema``)."""

from __future__ import annotations

import dataclasses
import json
import math
import os
import re
import struct
import threading
import typing
from collections.abc import Callable
from pathlib import Path
from typing import Any

import can
import canopen
import numpy as np
import pytest
import yaml

from kneectl.bus.bringup import Bringup, BringupError
from kneectl.bus.spec import BusSpec
from kneectl.config import SOURCE_TREE_CONFIG, Config, ConfigError, edited_yaml, parse_config
from kneectl.control.feasibility import admit_gait
from kneectl.control.kernel import ControllerArrays
from kneectl.control.trajectory import gait_cycle_s, gait_shape
from kneectl.daemon import service
from kneectl.daemon.engine import loop_parameters, realtime_setup, telemetry_rows
from kneectl.daemon.protocol import ProtocolError, parse_request
from kneectl.plant import plant_vector
from kneectl.simulate import run_simulation

ROOT = Path(__file__).resolve().parents[2]
Probe = Callable[[Config], Any]


def leaf_keys(cls: type, prefix: str = "") -> list[str]:
    """Dotted paths of the schema's leaves (a mapping of sections, plant.subjects, is one)."""
    keys = []
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        tp = hints[f.name]
        if dataclasses.is_dataclass(tp) and isinstance(tp, type):
            keys += leaf_keys(tp, f"{prefix}{f.name}.")
        else:
            keys.append(prefix + f.name)
    return keys


# --- consumers ---------------------------------------------------------------------------------


def params(cfg: Config) -> Any:
    return loop_parameters(cfg, 1, 3, 16)


def controller(cfg: Config) -> Any:
    return ControllerArrays(cfg).p


def gait(cfg: Config) -> Any:
    shape = gait_shape(cfg.trajectory.gait)
    return (shape.a, shape.b, gait_cycle_s(cfg.trajectory.gait, 2.0))


def plant(cfg: Config) -> Any:
    """The plant of the config's subject, and of subject A."""
    return (plant_vector(cfg, None, drive_train=True), plant_vector(cfg, "A", drive_train=True))


def admission(cfg: Config) -> Any:
    """What the daemon predicts of a gait before it starts (peak load, bounds, top speed)."""
    a = admit_gait(cfg, 1.0)
    return (a.load, a.torque_bound_nm, a.velocity_bound_dps, a.highest_admissible_speed_kph)


def simulation(cfg: Config) -> Any:
    result = run_simulation(cfg, cycles=1)
    return (len(result.data), result.data[:50])


def simulation_cycles(cfg: Config) -> Any:
    return len(run_simulation(cfg, speed_kph=cfg.trajectory.gait.max_speed_kph, force=True).data)


def configured(cfg: Config) -> Any:
    _cfg, spec, socket_path, telemetry_dir, state_dir = service.configured(cfg, None, None, None)
    return (str(spec), socket_path, str(telemetry_dir), str(state_dir))


def realtime_required(cfg: Config) -> Any:
    """Whether start-up refuses a cycle thread that got no SCHED_FIFO."""
    return service.realtime_refusal(cfg.daemon, "SCHED_FIFO", "SCHED_OTHER")


def requests(cfg: Config) -> Any:
    """What the control socket accepts at the edges of the ranges the config sets."""
    answers: list[object] = []
    for body in (
        {"cmd": "gait", "speed_kph": 1.2, "cycles": 1000},
        {"cmd": "gait", "speed_kph": 1.2, "cycles": 1001},
        {"cmd": "gait", "speed_kph": cfg.trajectory.gait.max_speed_kph * 1.1, "cycles": 1},
        {"cmd": "jog", "target_deg": 10.0},
        {"cmd": "jog", "target_deg": 10.0, "speed_dps": 100.0},
    ):
        try:
            answers.append(parse_request(json.dumps(body).encode(), cfg).args)
        except ProtocolError as exc:
            answers.append(exc.message)
    return answers


class FakeSdo:
    def __init__(self, values: dict[tuple[int, int], bytes]) -> None:
        self.values = dict(values)
        self.RESPONSE_TIMEOUT = 0.0

    def download(self, index: int, sub: int, data: bytes) -> None:
        self.values[(index, sub)] = bytes(data)

    def upload(self, index: int, sub: int) -> bytes:
        return self.values[(index, sub)]


def bringup(cfg: Config) -> Any:
    """The SDO writes of bring-up (and what it refuses), against a drive of the shipped
    config's rated torque and a sensor of its resolution."""
    up = Bringup(canopen.Network(), cfg, lambda _m, _kv: None)
    timeouts = (up.drive.sdo.RESPONSE_TIMEOUT, up.sensor.sdo.RESPONSE_TIMEOUT)
    drive = FakeSdo({(0x6061, 0): struct.pack("<b", 10), (0x6076, 0): struct.pack("<I", 444000)})
    sensor = FakeSdo({(0x6001, 0): struct.pack("<I", 65536)})
    up.drive.sdo = drive
    up.sensor.sdo = sensor
    try:
        up.configure()
    except BringupError as exc:
        return (timeouts, str(exc))
    return (timeouts, sorted(drive.values.items()), sorted(sensor.values.items()))


def boot_wait(cfg: Config) -> Any:
    """Bring-up's wait for boot-ups, on a bus nobody answers (names the time it waited)."""
    bus = can.Bus(interface="virtual", channel=f"keys-{os.getpid()}-{threading.get_ident()}")
    network = canopen.Network(bus)
    network.connect()
    try:
        Bringup(network, cfg, lambda _m, _kv: None).reset_and_wait_for_boot()
    except BringupError as exc:
        return str(exc)
    finally:
        network.disconnect()
    return None


def control_socket(cfg: Config, tmp: Path) -> Any:
    """The control socket's mode and group, as the daemon creates it."""
    path = tmp / f"c{os.getpid()}-{threading.get_ident()}.sock"
    daemon = service.Daemon(cfg, BusSpec("virtual", "x"), str(path), tmp)
    try:
        server = daemon._open_control_socket()
    except service.StartupError as exc:
        return str(exc)
    try:
        st = path.stat()
        return (st.st_mode & 0o777, st.st_gid)
    finally:
        server.close()


def realtime(cfg: Config) -> Any:
    """What the cycle thread gets of its real-time settings (on a thread of its own here)."""
    got: list[Any] = []
    thread = threading.Thread(target=lambda: got.append(realtime_setup(cfg.daemon)))
    thread.start()
    thread.join()
    rt = got[0]
    return (rt.scheduler, rt.cpu, rt.warnings)


def trial_files(cfg: Config) -> Any:
    """A trial of 2 s of torque-on rows (0.3 MB raw) and what of it the writer keeps."""
    import tempfile

    from kneectl import trials
    from kneectl.daemon.layout import TELEMETRY, State
    from kneectl.daemon.telemetry import TelemetryWriter

    rows = np.zeros(2000, TELEMETRY)
    rows["cycle"] = np.arange(len(rows))
    rows["state"] = State.ENABLED

    class Loop:
        def drain_telemetry(self) -> np.ndarray:
            return rows[:0]

    with tempfile.TemporaryDirectory() as tmp:
        w = TelemetryWriter(Loop(), Path(tmp), cfg)  # type: ignore[arg-type]
        w._take(rows)
        assert w.trial is not None
        kept = (w.trial.rows, w.trial.info["subject"]["label"])
        w.close()
        return (kept, [t.info["rows"] for t in trials.list_trials(Path(tmp))])


def watchdog(cfg: Config) -> Any:
    """Whether the daemon sends WATCHDOG=1 when its last good cycle is 60 ms old."""
    from kneectl.bus.native import monotonic_ns
    from kneectl.daemon.layout import STATUS

    status = np.zeros(1, STATUS)
    status[0]["timing"]["last_cycle_ok_ns"] = monotonic_ns() - 60_000_000

    class Loop:
        def snapshot(self) -> Any:
            return status[0]

    class Notifier:
        watchdog_interval_s = 0.0
        sent = 0

        def watchdog(self) -> None:
            self.sent += 1

        def status(self, text: str) -> None:
            pass

    daemon = service.Daemon(cfg, BusSpec("virtual", "x"), "/nonexistent.sock", Path("."))
    daemon.loop = Loop()  # type: ignore[assignment]
    daemon.notifier = notifier = Notifier()  # type: ignore[assignment]
    daemon._tend_systemd()
    return notifier.sent


def simulator(cfg: Config) -> Any:
    """firmware_sim, built from the config (not started)."""
    from firmware_sim.drive import drive_boot_values
    from firmware_sim.runtime import Simulator

    sim = Simulator(cfg, "A")
    a = sim.arrays
    sim.link.close()
    return (
        int(a.cycle[0]["idle_tick_ns"]),
        int(a.cycle[0]["sync_lost_periods"]),
        int(a.cycle[0]["bitrate"]),  # the wire model's
        int(a.leg[0]["step_ns"]),
        tuple(a.leg_state),
        float(a.sensor[0]["noise_rad"]),
        sorted(drive_boot_values(cfg).items()),
    )


def monitor_reads_its_period(cfg: Config) -> Any:
    """firmware_sim's --monitor is the one reader: it hands the period to its Monitor."""
    source = (ROOT / "firmware_sim" / "cli.py").read_text()
    assert re.search(r"Monitor\(\s*sys\.stderr,\s*cfg\.simulator\.monitor_period_s\s*\)", source)
    from firmware_sim.monitor import Monitor

    return Monitor(open(os.devnull, "w"), cfg.simulator.monitor_period_s).period_s


# --- which consumer shows each key's effect ---------------------------------------------------

_PER_SECTION: dict[str, Probe] = {
    "model.": controller,
    "controller.": controller,
    "limits.": params,
    "loop.": params,
    "drive.": params,
    "plant.": plant,
    "simulation.": simulation,
    "simulator.": simulator,
    "wearer.": admission,
}
PROBES: dict[str, Probe | str] = {
    "model.gravity_mps2": plant,
    "controller.rbf.enabled": controller,
    "trajectory.gait.reference_speed_kph": gait,
    "trajectory.gait.reference_cycle_s": gait,
    "trajectory.gait.cycle_speed_exponent": gait,
    "trajectory.gait.min_angle_deg": gait,
    "trajectory.gait.max_angle_deg": gait,
    "trajectory.gait.harmonics": gait,
    "trajectory.gait.max_speed_kph": requests,
    "trajectory.gait.limit_fraction": admission,
    "trajectory.jog.default_speed_dps": requests,
    "trajectory.jog.max_speed_dps": requests,
    "limits.torque_max_nm": controller,
    "bus.interface": configured,
    "bus.channel": configured,
    "bus.drive_node_id": params,
    "bus.sensor_node_id": params,
    "bus.master_node_id": params,
    "bus.heartbeat_period_ms": params,
    "bus.bitrate": simulator,
    "drive.motor_rated_torque_nm": bringup,
    "drive.max_torque_permille": bringup,
    "drive.motor_rotor_inertia_kgm2": plant,
    "sensor.resolution_counts_per_turn": params,
    "sensor.mounting_offset_deg": params,
    "sensor.noise_deg": simulator,
    "simulation.cycles": simulation_cycles,
    "simulator.monitor_period_s": monitor_reads_its_period,
    "daemon.socket_path": configured,
    "daemon.telemetry_dir": configured,
    "daemon.state_dir": configured,
    "daemon.require_realtime": realtime_required,
    "daemon.socket_mode": "control_socket",
    "daemon.socket_group": "control_socket",
    "daemon.telemetry_ring_s": telemetry_rows,
    "daemon.realtime_priority": realtime,
    "daemon.cpu": realtime,
    "daemon.rx_window_s": params,
    "daemon.state_timeout_s": params,
    "daemon.stop_duration_s": params,
    "daemon.standstill_dps": params,
    "daemon.fault_torque_free_s": params,
    "daemon.boot_timeout_s": boot_wait,
    "daemon.sdo_timeout_s": bringup,
    "daemon.drive_heartbeat_ms": params,
    "daemon.sensor_heartbeat_ms": params,
    "daemon.drive_heartbeat_consumer_ms": bringup,
    "daemon.quick_stop_option_code": bringup,
    "daemon.gait_approach_speed_dps": params,
    "daemon.max_gait_cycles": requests,
    "daemon.watchdog_stale_s": watchdog,
    "telemetry.max_total_mb": trial_files,
    "telemetry.subject": trial_files,
}
# another valid value where scaling the shipped one is not (strings, signs, ranges)
CHANGED: dict[str, Any] = {
    "bus.interface": "socketcan",
    "bus.channel": "239.74.163.2",
    "daemon.socket_path": "/run/kneectl/other.sock",
    "daemon.telemetry_dir": "/var/lib/kneectl/other",
    "daemon.state_dir": "/var/lib/kneectl-other",
    "daemon.socket_mode": "0600",
    "daemon.socket_group": "daemon",
    "daemon.cpu": 0,
    "daemon.max_gait_cycles": 1001,
    "daemon.boot_timeout_s": 0.025,
    "daemon.watchdog_stale_s": 0.07,
    "telemetry.max_total_mb": 0.2,
    "telemetry.subject": "S07",
    "plant.subject": "B",
    "plant.subjects": {"A": {"height_m": 1.5, "mass_kg": 50.0}},
    "plant.knee_passive_rest_angle_deg": 12.0,
    "trajectory.gait.min_angle_deg": 2.0,
    "trajectory.jog.default_speed_dps": 25.0,
    "limits.angle_min_deg": -4.0,
    "limits.soft_angle_min_deg": -1.0,  # the gait's range (0-60°) must stay inside them
    "limits.soft_angle_max_deg": 62.0,
    "trajectory.gait.max_angle_deg": 58.0,
    "limits.torque_max_nm": 40.0,
    "bus.drive_node_id": 3,
    "bus.master_node_id": 0x7E,
    "drive.gear_efficiency": 0.99,
    "sensor.mounting_offset_deg": 7.0,
    "sensor.noise_deg": 0.05,
    "simulation.initial_angle_deg": 12.0,
    "simulator.initial_angle_deg": 12.0,
    "controller.rbf.angle_centres_deg.start": -5.0,
    "controller.rbf.velocity_centres_dps.start": -150.0,
    "daemon.quick_stop_option_code": 6,
    "trajectory.gait.limit_fraction": 0.7,  # the envelope's most is 0.8, the shipped value
    "drive.motor_rated_torque_nm": 0.5,
}
# the shipped value is not what a probe can see change from (a 5 s wait; a stale-enough age)
BASE: dict[str, Any] = {"daemon.boot_timeout_s": 0.02, "daemon.watchdog_stale_s": 0.05}


def probe_of(key: str) -> Probe | str:
    if key in PROBES:
        return PROBES[key]
    for prefix, probe in _PER_SECTION.items():
        if key.startswith(prefix):
            return probe
    raise KeyError(key)


def shipped_value(key: str) -> Any:
    node: Any = yaml.safe_load(SOURCE_TREE_CONFIG.read_text())
    for part in key.split("."):
        node = node[part]
    return node


def changed_value(key: str) -> Any:
    if key in CHANGED:
        return CHANGED[key]
    value = shipped_value(key)
    if isinstance(value, bool):
        return not value
    if isinstance(value, int):
        return value + 1 if value >= 0 else value - 1
    return value * 1.2 if value else 0.1


def same(a: Any, b: Any) -> bool:
    if isinstance(a, np.ndarray | np.void) or isinstance(b, np.ndarray | np.void):
        return bool(np.asarray(a).tobytes() == np.asarray(b).tobytes())
    if isinstance(a, tuple | list) and isinstance(b, tuple | list):
        return len(a) == len(b) and all(same(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    return bool(a == b)


KEYS = leaf_keys(Config)


def test_every_key_of_the_schema_has_a_consumer_here() -> None:
    missing = []
    for key in KEYS:
        try:
            probe_of(key)
        except KeyError:
            missing.append(key)
    assert not missing, f"keys no test shows an effect of: {missing}"
    assert set(PROBES) <= set(KEYS) and set(CHANGED) <= set(KEYS)


@pytest.mark.parametrize("key", KEYS)
def test_changing_a_key_changes_what_reads_it(key: str, tmp_path: Path) -> None:
    base_edits = {k: v for k, v in BASE.items() if k == key}
    try:
        base = parse_config(edited_yaml(SOURCE_TREE_CONFIG, base_edits))
        other = parse_config(edited_yaml(SOURCE_TREE_CONFIG, {key: changed_value(key)}))
    except ConfigError as exc:  # pragma: no cover - a table entry to fix
        pytest.fail(f"{key}: the changed value is no valid config: {exc}")
    probe = probe_of(key)
    if probe == "control_socket":
        before, after = control_socket(base, tmp_path), control_socket(other, tmp_path)
    else:
        assert callable(probe)
        before, after = probe(base), probe(other)
    assert not same(before, after), f"{key}: {changed_value(key)!r} changes nothing ({before!r})"

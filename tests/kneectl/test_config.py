"""The config loader: the shipped file loads; every kind of bad input names what is wrong."""

from __future__ import annotations

import dataclasses
import re
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
import yaml

from kneectl.config import (
    BENCH_PROFILE,
    SOURCE_TREE_CONFIG,
    Config,
    ConfigError,
    edited_yaml,
    load_config,
    parse_config,
    profile_changes,
)

SHIPPED = SOURCE_TREE_CONFIG.read_text(encoding="utf-8")


def edited(path: str, value: object) -> str:
    """The shipped config with one key (dotted path) set to value (or removed if ...)."""
    data = yaml.safe_load(SHIPPED)
    *parents, leaf = path.split(".")
    node = data
    for key in parents:
        node = node[key]
    if value is ...:
        del node[leaf]
    else:
        node[leaf] = value
    return yaml.safe_dump(data)


def test_shipped_config_loads_into_frozen_typed_objects() -> None:
    cfg = load_config(SOURCE_TREE_CONFIG)
    assert isinstance(cfg, Config)
    assert cfg.model.link_mass_kg == 1.2871
    assert cfg.bus.master_node_id == 0x7F
    assert cfg.controller.rbf.node_count == 17 * 11 * 7
    assert cfg.plant.subjects["B"].mass_kg == 87.0
    with pytest.raises(AttributeError):
        cfg.loop.period_s = 0.002  # type: ignore[misc]


def test_environment_variable_selects_the_file(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    other = tmp_path / "k.yaml"
    other.write_text(edited("loop.period_s", 0.002))
    monkeypatch.setenv("KNEECTL_CONFIG", str(other))
    assert load_config().loop.period_s == 0.002


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"nope\.yaml: config file not found"):
        load_config(tmp_path / "nope.yaml")


def test_directory_instead_of_file(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="is a directory"):
        load_config(tmp_path)


def test_yaml_syntax_error_names_the_line() -> None:
    broken = SHIPPED.replace("  c2_nms_per_rad: 80.0", "  c2_nms_per_rad: [80.0", 1)
    line = SHIPPED.splitlines().index("  c2_nms_per_rad: 80.0") + 1
    with pytest.raises(ConfigError, match=r"YAML syntax error at line \d+") as info:
        parse_config(broken, "k.yaml")
    reported = int(re.search(r"line (\d+)", str(info.value)).group(1))  # type: ignore[union-attr]
    assert line <= reported <= line + 2


def test_empty_file() -> None:
    with pytest.raises(ConfigError, match="empty"):
        parse_config("", "k.yaml")


def test_top_level_not_a_mapping() -> None:
    with pytest.raises(ConfigError, match="expected a mapping"):
        parse_config("- 1\n- 2\n")


@pytest.mark.parametrize(
    ("path", "value", "message"),
    [
        # unknown key
        (
            "controller.c3_per_s",
            1.0,
            r"controller\.c3_per_s: unknown key \(expected one of: c1_per_s",
        ),
        ("bogus", 1, r"^<string>: bogus: unknown key"),
        # missing key
        ("controller.c1_per_s", ..., r"controller\.c1_per_s: missing"),
        # wrong type
        ("controller.c1_per_s", "fast", r"controller\.c1_per_s: expected a number, got 'fast'"),
        (
            "controller.rbf.enabled",
            "yes please",
            r"controller\.rbf\.enabled: expected true or false",
        ),
        (
            "limits.pdo_missing_cycles",
            2.5,
            r"limits\.pdo_missing_cycles: expected an integer, got 2\.5",
        ),
        ("bus.channel", 239, r"bus\.channel: expected a string, got 239"),
        ("controller.rbf", 3, r"controller\.rbf: expected a mapping"),
        ("controller.c1_per_s", True, r"expected a number, got True"),
        ("controller.c1_per_s", float("nan"), r"expected a finite number"),
        # out of range
        (
            "controller.c2_nms_per_rad",
            -3.0,
            r"controller\.c2_nms_per_rad: expected a number > 0, got -3\.0",
        ),
        ("loop.period_s", 0.0, r"loop\.period_s: expected a number in \[0\.0001, 1\], got 0\.0"),
        ("loop.period_s", -0.001, r"loop\.period_s: expected a number in"),
        ("bus.drive_node_id", 128, r"bus\.drive_node_id: expected a number in \[1, 127\]"),
        ("bus.interface", "pcan", r"bus\.interface: expected one of 'socketcan'"),
        ("plant.subject", "D", r"plant\.subject: expected one of 'none', 'A', 'B', 'C'"),
        (
            "controller.rbf.angle_centres_deg.count",
            0,
            r"angle_centres_deg\.count: expected a number >= 1",
        ),
        # limits in the wrong order, and other relations between keys
        (
            "limits.angle_max_deg",
            -10.0,
            r"limits\.angle_max_deg: must be greater than angle_min_deg",
        ),
        (
            "limits.soft_angle_min_deg",
            -20.0,
            r"limits\.soft_angle_min_deg: soft limits must lie within",
        ),
        (
            "trajectory.gait.max_angle_deg",
            -1.0,
            r"trajectory\.gait\.max_angle_deg: must be greater",
        ),
        (
            "controller.rbf.velocity_centres_dps.stop",
            -300.0,
            r"velocity_centres_dps\.stop: must be greater than start",
        ),
        (
            "bus.sensor_node_id",
            1,
            r"bus\.sensor_node_id: node-ids of drive, sensor and master must differ",
        ),
        ("controller.tau2_s", 0.0005, r"controller\.tau2_s: must be at least the loop period"),
        ("limits.torque_max_nm", 500.0, r"limits\.torque_max_nm: exceeds what the drive can give"),
        # a window shorter than the SYNC and three TPDOs take at 1 Mbit/s (380 µs)
        (
            "daemon.rx_window_s",
            0.00037,
            r"daemon\.rx_window_s: must be longer than .* on the wire at bus\.bitrate \(380 µs",
        ),
        ("bus.bitrate", 250000, r"daemon\.rx_window_s: .* bus\.bitrate \(1520 µs"),
    ],
)
def test_bad_value_is_refused_with_its_key_path(path: str, value: object, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        parse_config(edited(path, value))


def test_error_carries_the_key_path_and_source() -> None:
    with pytest.raises(ConfigError) as info:
        parse_config(edited("limits.velocity_max_dps", 0), "/etc/kneectl/kneectl.yaml")
    assert info.value.key_path == "limits.velocity_max_dps"
    assert info.value.source == "/etc/kneectl/kneectl.yaml"
    assert str(info.value).startswith("/etc/kneectl/kneectl.yaml: limits.velocity_max_dps:")


@pytest.mark.parametrize(
    ("content", "needle"),
    [
        (None, "config file not found"),
        ("model: [\n", "YAML syntax error at line"),
        ("model: 1\n", "model: expected a mapping"),
    ],
)
def test_cli_prints_one_line_and_exits_2(tmp_path: Path, content: str | None, needle: str) -> None:
    path = tmp_path / "k.yaml"
    if content is not None:
        path.write_text(content)
    proc = subprocess.run(
        [sys.executable, "-m", "kneectl", "simulate", "--config", str(path), "--cycles", "1"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2
    assert proc.stdout == ""
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert needle in lines[0]
    assert "Traceback" not in proc.stderr


@pytest.mark.parametrize("loader", ["config", "design"])
def test_both_loaders_report_a_character_yaml_refuses_in_one_line(loader: str) -> None:
    """kneectl/config.py's schema helper serves both files (the design loader once had its
    own copy, which printed this error over two lines)."""
    from kneectl.design.config import parse_design_config

    parse = parse_config if loader == "config" else parse_design_config
    with pytest.raises(ConfigError) as info:
        parse("model: \x01\n", f"{loader}.yaml")
    assert "\n" not in str(info.value)
    assert str(info.value).startswith(f"{loader}.yaml: YAML error: ")


@pytest.mark.parametrize("key", ["daemon.arrived_tolerance_deg"])
def test_keys_that_did_nothing_are_gone_from_the_schema(key: str) -> None:
    """No code ever read the jog's arrival tolerance. A file that still sets it is refused
    with the key's path."""
    with pytest.raises(ConfigError, match=rf"{re.escape(key)}: unknown key"):
        parse_config(edited(key, 1))


# --- profiles: the bench profile and the rules of ``extends`` --------------------------------


def _flatten(node: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in node.items():
        path = f"{prefix}.{key}" if prefix else key
        out.update(_flatten(value, path) if isinstance(value, dict) else {path: value})
    return out


def test_the_bench_profile_is_the_shipped_config_but_for_its_tolerances() -> None:
    bench = dataclasses.asdict(load_config(BENCH_PROFILE))
    shipped = dataclasses.asdict(load_config(SOURCE_TREE_CONFIG))
    changed = {k for k, v in _flatten(bench).items() if _flatten(shipped)[k] != v}
    assert changed == set(profile_changes(BENCH_PROFILE))
    assert changed == {
        "limits.pdo_missing_cycles",
        "limits.overruns_in_row",
        "limits.heartbeat_lost_periods",
        "limits.held_cycles_max",
        "limits.window_cycles",
        "limits.pdo_missing_in_window_max",
        "limits.held_in_window_max",
        "limits.encoder_disagreement_in_window_max",
        "daemon.drive_heartbeat_consumer_ms",
        "daemon.require_realtime",
    }
    for key in changed:  # each one loosens the exoskeleton's value, and says why in its line
        b, s = _flatten(bench)[key], _flatten(shipped)[key]
        assert (s and not b) if isinstance(b, bool) else b > s, key
    lines = BENCH_PROFILE.read_text().splitlines()
    for key in changed:
        leaf = key.split(".")[-1]
        line = next(line for line in lines if line.strip().startswith(leaf + ":"))
        assert "#" in line, line


def _profile(tmp_path: Path, text: str, base: str = SHIPPED) -> Path:
    (tmp_path / "base.yaml").write_text(base)
    profile = tmp_path / "profile.yaml"
    profile.write_text(text)
    return profile


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("extends: base.yaml\nlimits:\n  pdo_missing_cyclez: 25\n",
         r"profile\.yaml: limits\.pdo_missing_cyclez: not in the base file"),
        ("extends: base.yaml\nlimits:\n  pdo_missing_cycles: 0\n",
         r"profile\.yaml: limits\.pdo_missing_cycles: expected a number >= 1"),
        ("extends: nowhere.yaml\n", r"nowhere\.yaml: base file not found"),
        ("extends: profile.yaml\n", r"extends: profile\.yaml extends itself"),
        ("extends: 3\n", r"extends: expected the base file's name"),
        ("extends: base.yaml\nlimits: 3\n", r"limits: expected a mapping"),
    ],
)
def test_a_bad_profile_is_refused_naming_the_key(tmp_path: Path, text: str, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        load_config(_profile(tmp_path, text))


def test_a_profile_is_read_like_the_file_it_stands_for(tmp_path: Path) -> None:
    profile = _profile(tmp_path, "extends: base.yaml\nloop:\n  period_s: 0.002\n")
    standalone = tmp_path / "standalone.yaml"
    standalone.write_text(edited_yaml(profile, {}))
    assert load_config(standalone) == load_config(profile)
    assert load_config(profile).loop.period_s == 0.002
    assert load_config(profile).limits == load_config(tmp_path / "base.yaml").limits


def test_the_bit_rate_is_the_one_the_interface_is_set_to() -> None:
    """bus.bitrate is what the daemon's receive window is checked against and what
    firmware_sim's wire model sends at; systemd/80-can0.network sets the interface."""
    unit = (SOURCE_TREE_CONFIG.parent.parent / "systemd" / "80-can0.network").read_text()
    rate = re.search(r"^BitRate=(\d+)([kM]?)$", unit, re.M)
    assert rate is not None
    bits = int(rate.group(1)) * {"": 1, "k": 1000, "M": 1_000_000}[rate.group(2)]
    assert load_config(SOURCE_TREE_CONFIG).bus.bitrate == bits


def test_the_exoskeleton_requires_real_time_and_the_bench_profile_does_not() -> None:
    from kneectl.config import BENCH_PROFILE, SOURCE_TREE_CONFIG, load_config

    assert load_config(SOURCE_TREE_CONFIG).daemon.require_realtime
    assert not load_config(BENCH_PROFILE).daemon.require_realtime
    with pytest.raises(ConfigError, match=r"daemon\.require_realtime"):
        parse_config(edited("daemon.realtime_priority", 0))


# --- the safety envelope (BRIEF §4) ------------------------------------------------------------


def _edited_many(edits: dict[str, Any]) -> str:
    return edited_yaml(SOURCE_TREE_CONFIG, edits)


@pytest.mark.parametrize(
    ("edits", "key", "bound"),
    [
        # the angle limits within the mechanical stops (the sensor wraps at ±180°)
        ({"limits.angle_min_deg": -90.0}, "limits.angle_min_deg", "envelope's -10"),
        ({"limits.angle_max_deg": 200.0}, "limits.angle_max_deg", "envelope's 120"),
        ({"limits.velocity_max_dps": 1e6}, "limits.velocity_max_dps", "envelope's 250"),
        # 0x6076 × 0x6072 would allow this one: the compiled-in ceiling does not
        (
            {"limits.torque_max_nm": 65.0, "drive.max_torque_permille": 4000},
            "limits.torque_max_nm",
            "envelope's 60",
        ),
        ({"limits.torque_max_nm": 600.0}, "limits.torque_max_nm", "exceeds what the drive"),
        ({"limits.tracking_error_deg": 1e6}, "limits.tracking_error_deg", "envelope's 20"),
        ({"limits.encoder_disagreement_deg": 90.0}, "limits.encoder_disagreement_deg", "10"),
        ({"trajectory.gait.limit_fraction": 1.0}, "trajectory.gait.limit_fraction", "0.8"),
        (
            {"daemon.drive_heartbeat_consumer_ms": 65535},
            "daemon.drive_heartbeat_consumer_ms",
            "envelope's 200",
        ),
        # every "lost" detection ≤ 200 ms: PDO missing, held, the window, disagreement,
        # overruns (× the period), heartbeat lost (× its period)
        ({"limits.pdo_missing_cycles": 1_000_000}, "limits.pdo_missing_cycles", "200 ms"),
        ({"limits.pdo_missing_cycles": 201}, "limits.pdo_missing_cycles", "200 cycles"),
        ({"limits.held_cycles_max": 200}, "limits.held_cycles_max", "201 ms"),
        (
            {"limits.encoder_disagreement_cycles": 100_000},
            "limits.encoder_disagreement_cycles",
            "200 ms",
        ),
        ({"limits.overruns_in_row": 1000}, "limits.overruns_in_row", "1000 ms"),
        ({"limits.heartbeat_lost_periods": 21}, "limits.heartbeat_lost_periods", "210 ms"),
        (
            {"daemon.drive_heartbeat_ms": 100, "limits.heartbeat_lost_periods": 3},
            "limits.heartbeat_lost_periods",
            "300 ms",
        ),
        (
            {"loop.period_s": 0.005, "daemon.rx_window_s": 0.004, "controller.tau2_s": 0.01},
            "limits.window_cycles",
            "250 ms",
        ),
        # a quick stop with a ramp: 0 lets the leg fall
        ({"daemon.quick_stop_option_code": 0}, "daemon.quick_stop_option_code", "ramp"),
        ({"daemon.quick_stop_option_code": 3}, "daemon.quick_stop_option_code", "ramp"),
        # the gait inside the soft limits
        ({"trajectory.gait.max_angle_deg": 62.0}, "trajectory.gait.min_angle_deg", "soft limits"),
        ({"trajectory.gait.min_angle_deg": -2.0}, "trajectory.gait.min_angle_deg", "soft limits"),
    ],
)
def test_a_config_outside_the_safety_envelope_is_refused_naming_key_and_bound(
    edits: dict[str, Any], key: str, bound: str
) -> None:
    with pytest.raises(ConfigError) as info:
        parse_config(_edited_many(edits))
    assert info.value.key_path == key, str(info.value)
    assert bound in str(info.value), str(info.value)


@pytest.mark.parametrize("code", [1, 2, 5, 6])
def test_every_quick_stop_with_a_ramp_is_accepted(code: int) -> None:
    assert parse_config(edited("daemon.quick_stop_option_code", code)).daemon


def test_the_shipped_config_and_the_bench_profile_are_inside_the_envelope() -> None:
    """The bench profile's tolerances were sized for 200 ms (etc/kneectl-bench.yaml)."""
    from kneectl.config import LOST_DETECTION_MAX_S, check_envelope, lost_detections_s

    for cfg in (load_config(SOURCE_TREE_CONFIG), load_config(BENCH_PROFILE)):
        check_envelope(cfg)
        assert all(s <= LOST_DETECTION_MAX_S for _key, s in lost_detections_s(cfg))
    bench = dict(lost_detections_s(load_config(BENCH_PROFILE)))
    assert bench["limits.overruns_in_row"] == pytest.approx(0.150)
    assert bench["limits.heartbeat_lost_periods"] == pytest.approx(0.100)


def test_the_gaits_fit_spans_exactly_its_configured_range() -> None:
    """What the config's gait-range check relies on (kneectl/control/trajectory.py)."""
    import math

    import numpy as np

    from kneectl.control import trajectory as tr

    gait = load_config().trajectory.gait
    traj = tr.new_trajectory()
    tr.set_gait(traj, tr.gait_shape(gait), 0.0, 1.0)
    angles = np.degrees(tr.sample(traj, np.arange(4000) / 4000)[:, 0])
    assert math.isclose(angles.min(), gait.min_angle_deg, abs_tol=1e-3)
    assert math.isclose(angles.max(), gait.max_angle_deg, abs_tol=1e-3)

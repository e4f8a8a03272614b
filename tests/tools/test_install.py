"""tools/install into a staging root (``--root``), as an image build or CI would run it.

One install per module (a venv from requirements/runtime.lock: ~30 s, the index or pip's
cache); the tests read the tree it made. The install under a real systemd, started, is
tools/install-vm (docs/deployment.md).
"""

from __future__ import annotations

import importlib.util
import os
import shutil
import subprocess
import sys
import zipfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import yaml

from tests.busutil import REPO_ROOT

INSTALL = REPO_ROOT / "tools" / "install"
HOST_UNITS = Path("/usr/lib/systemd/system")


def _load_installer() -> Any:
    spec = importlib.util.spec_from_file_location("installer", REPO_ROOT / "tools/installer.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # its dataclasses look themselves up there
    spec.loader.exec_module(module)
    return module


installer = _load_installer()


def install(root: Path, *args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [str(INSTALL), "--root", str(root), *args],
        capture_output=True,
        text=True,
        timeout=600,
        env={"PATH": "/usr/local/bin:/usr/bin:/bin:/usr/sbin:/sbin", "PYTHON": sys.executable},
    )


@pytest.fixture(scope="module")
def wheel(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The checkout's wheel, built as tools/install builds it."""
    path: Path = installer.build_wheel(tmp_path_factory.mktemp("wheel"))
    return path


@pytest.fixture(scope="module")
def staged(tmp_path_factory: pytest.TempPathFactory, wheel: Path) -> Iterator[Path]:
    root = tmp_path_factory.mktemp("root")
    proc = install(root, "--wheel", str(wheel))
    assert proc.returncode == 0, proc.stdout + proc.stderr
    (root / "install.log").write_text(proc.stdout)
    yield root


def release_of(root: Path) -> Path:
    link = root / "opt/kneectl/venv"
    assert link.is_symlink()
    target = Path(str(link.readlink()))
    assert not target.is_absolute(), target  # right under any root
    return root / "opt/kneectl" / target


def analyze_root(staged: Path, tmp_path: Path) -> Path:
    """The staged tree plus this machine's own units (sysinit.target …), which
    systemd-analyze verify needs to load the service's default dependencies."""
    assert HOST_UNITS.is_dir(), "systemd is missing: tools/test installs Debian's package"
    root = tmp_path / "verify-root"
    shutil.copytree(staged, root, symlinks=True)
    shutil.copytree(HOST_UNITS, root / "usr/lib/systemd/system", symlinks=True)
    return root


def test_the_venv_holds_the_wheel_and_exactly_the_runtime_lock(staged: Path) -> None:
    release = release_of(staged)
    freeze = subprocess.run(
        [str(release / "bin/python"), "-m", "pip", "list", "--format=freeze"],
        capture_output=True,
        text=True,
        check=True,
    ).stdout.split()
    installed = {line.split("==")[0].lower().replace("_", "-") for line in freeze}
    lock = (REPO_ROOT / "requirements/runtime.lock").read_text()
    locked = {
        line.split("==")[0] for line in lock.splitlines() if line[:1].isalpha() and "==" in line
    }
    assert installed == locked | {"kneectl", "pip"}, installed ^ (locked | {"kneectl", "pip"})
    assert not any(p.startswith("pytest") or p.startswith("matplotlib") for p in installed)


def test_scripts_name_the_real_paths_not_the_staging_root(staged: Path) -> None:
    release = release_of(staged)
    real = "/" + str(release.relative_to(staged))
    script = (release / "bin/kneectl").read_text()
    assert script.startswith(f"#!{real}/bin/python\n"), script[:200]
    for path in [*(release / "bin").iterdir(), *release.rglob("kneectl/**/*.pyc")]:
        if path.is_file() and not path.is_symlink():
            assert str(staged).encode() not in path.read_bytes(), path
    assert (staged / "usr/local/bin/kneectl").readlink() == Path("/opt/kneectl/venv/bin/kneectl")


def test_the_service_verifies_with_its_real_paths(staged: Path, tmp_path: Path) -> None:
    """(kneectl-vcan0.service runs /usr/sbin/ip, which a staging root has not: it is verified
    on this machine by tests/kneectl/daemon/test_systemd_units.py.)"""
    root = analyze_root(staged, tmp_path)
    proc = subprocess.run(
        [
            "systemd-analyze",
            "verify",
            f"--root={root}",
            "/usr/local/lib/systemd/system/kneectl.service",
        ],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 0 and proc.stderr.strip() == "", proc.stderr
    assert (staged / "usr/local/lib/systemd/system/kneectl-vcan0.service").is_file()
    assert (staged / "etc/systemd/system/multi-user.target.wants/kneectl.service").is_symlink()
    for name in ("80-can0.network", "80-can0.link"):
        assert (staged / "usr/local/lib/systemd/network" / name).is_file()


def test_verify_fails_when_the_daemon_is_not_where_the_unit_says(
    staged: Path, tmp_path: Path
) -> None:
    root = analyze_root(staged, tmp_path)
    (root / "opt/kneectl/venv").unlink()
    proc = subprocess.run(
        [
            "systemd-analyze",
            "verify",
            f"--root={root}",
            "/usr/local/lib/systemd/system/kneectl.service",
        ],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode != 0
    assert "/opt/kneectl/venv/bin/kneectl" in proc.stderr


def test_the_config_is_the_default_on_the_exoskeletons_bus(staged: Path) -> None:
    installed = yaml.safe_load((staged / "etc/kneectl/kneectl.yaml").read_text())
    default = yaml.safe_load((REPO_ROOT / "etc/kneectl.yaml").read_text())
    assert installed["bus"]["interface"] == "socketcan"
    assert installed["bus"]["channel"] == "can0"
    # the server lets only root, its own user and this group use the socket
    assert installed["daemon"]["socket_group"] == "kneectl"
    installed["bus"] = default["bus"]
    installed["daemon"]["socket_group"] = default["daemon"]["socket_group"]
    assert installed == default
    text = (staged / "etc/kneectl/kneectl.yaml").read_text()
    assert "# kneectl configuration" in text  # comments kept
    assert "accepted by this release" in (staged / "install.log").read_text()


def test_a_second_install_keeps_an_edited_config_and_puts_the_new_default_beside_it(
    staged: Path, tmp_path: Path
) -> None:
    root = tmp_path / "again"
    shutil.copytree(staged, root, symlinks=True)
    config = root / "etc/kneectl/kneectl.yaml"
    edited = config.read_text().replace("realtime_priority: 80", "realtime_priority: 70")
    config.write_text(edited)
    proc = install(root, "--no-warm")  # builds the wheel again
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "installed already" in proc.stdout  # the same source makes the same wheel
    assert config.read_text() == edited
    dist = root / "etc/kneectl/kneectl.yaml.dist"
    assert dist.read_text() == (staged / "etc/kneectl/kneectl.yaml").read_text()
    assert "edited here, kept" in proc.stdout


def test_the_production_values_are_set_in_their_sections_only() -> None:
    text = installer.production_config(REPO_ROOT / "etc/kneectl.yaml")
    source = (REPO_ROOT / "etc/kneectl.yaml").read_text()
    changed = [
        (a, b) for a, b in zip(source.splitlines(), text.splitlines(), strict=True) if a != b
    ]
    assert [b.split("#")[0].strip() for _, b in changed] == [
        "interface: socketcan",
        "channel: can0",
        "socket_group: kneectl",
    ]


def fake_wheel(directory: Path, name: str, version: str) -> Path:
    """A wheel with nothing but metadata, for pip's resolver to consider."""
    dist = f"{name.replace('-', '_')}-{version}"
    path = directory / f"{dist}-py3-none-any.whl"
    with zipfile.ZipFile(path, "w") as z:
        z.writestr(
            f"{dist}.dist-info/METADATA",
            f"Metadata-Version: 2.1\nName: {name}\nVersion: {version}\n",
        )
        z.writestr(
            f"{dist}.dist-info/WHEEL",
            "Wheel-Version: 1.0\nRoot-Is-Purelib: true\nTag: py3-none-any\n",
        )
        z.writestr(f"{dist}.dist-info/RECORD", "")
    return path


@pytest.mark.parametrize(
    ("version", "refused"), [("4.3.1", True), ("4.7.0", True), ("4.6.1", False)]
)
def test_a_dependency_outside_the_wheels_bounds_is_refused(
    staged: Path, wheel: Path, tmp_path: Path, version: str, refused: bool
) -> None:
    """What pip makes of the wheel with python-can pinned inside and outside the wheel's
    python-can>=4.4,<4.7 (tools/install resolves the lock and the wheel in one go)."""
    index = tmp_path / "index"
    index.mkdir()
    fake_wheel(index, "python-can", version)
    proc = subprocess.run(
        [
            str(release_of(staged) / "bin/python"),
            "-m",
            "pip",
            "install",
            "--dry-run",
            "--no-index",
            "--find-links",
            str(index),
            str(wheel),
            f"python-can=={version}",
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    out = proc.stdout + proc.stderr
    assert (proc.returncode != 0) is refused, out
    assert ("kneectl 0.1.0 depends on python-can<4.7 and >=4.4" in out) is refused, out


def test_rollback_returns_to_the_previous_release_and_back(staged: Path, tmp_path: Path) -> None:
    root = tmp_path / "rollback"
    shutil.copytree(staged, root, symlinks=True)
    current = Path(str((root / "opt/kneectl/venv").readlink()))
    older = root / "opt/kneectl/releases/0.0.9-000000000000"
    older.mkdir()
    os.utime(older, (1, 1))
    proc = install(root, "--rollback")
    assert proc.returncode == 0, proc.stderr
    assert (root / "opt/kneectl/venv").readlink() == Path("releases/0.0.9-000000000000")
    proc = install(root, "--rollback")
    assert (root / "opt/kneectl/venv").readlink() == current, proc.stdout


def test_uninstall_keeps_configs_telemetry_and_the_fault_latch(
    staged: Path, tmp_path: Path
) -> None:
    root = tmp_path / "uninstall"
    shutil.copytree(staged, root, symlinks=True)
    telemetry = root / "var/lib/kneectl/telemetry/kneectl-1.csv"
    telemetry.parent.mkdir(parents=True)
    telemetry.write_text("t_s\n")
    latch = root / "var/lib/kneectl/fault-latch.json"
    latch.write_text("{}")
    (root / "var/cache/kneectl/numba").mkdir(parents=True)
    proc = install(root, "--uninstall")
    assert proc.returncode == 0, proc.stderr
    assert not (root / "opt/kneectl").exists()
    assert not (root / "var/cache/kneectl").exists()
    assert not (root / "usr/local/lib/systemd/system/kneectl.service").exists()
    assert not (root / "usr/local/bin/kneectl").is_symlink()
    assert (root / "etc/kneectl/kneectl.yaml").is_file()
    assert telemetry.is_file() and latch.is_file()
    assert "kept /etc/kneectl" in proc.stdout


def test_an_unedited_config_follows_the_new_default(staged: Path, tmp_path: Path) -> None:
    root = tmp_path / "unedited"
    shutil.copytree(staged, root, symlinks=True)
    old_default = "# the default an older release shipped\n"
    (root / "opt/kneectl/shipped-kneectl.yaml").write_text(old_default)
    (root / "etc/kneectl/kneectl.yaml").write_text(old_default)  # as shipped: not edited
    proc = install(root, "--no-warm")
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "replaced by the new default" in proc.stdout
    new = (staged / "etc/kneectl/kneectl.yaml").read_text()
    assert (root / "etc/kneectl/kneectl.yaml").read_text() == new
    assert not (root / "etc/kneectl/kneectl.yaml.dist").exists()


def test_without_a_c_compiler_the_cycle_is_not_built_and_the_install_says_so(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    """The ahead-of-time build is an option of the install, not a condition of it: without
    a toolchain (or when the build fails) the daemon runs numba's cycle."""
    monkeypatch.setattr(installer.shutil, "which", lambda name: None)
    ran: list[object] = []
    monkeypatch.setattr(installer.subprocess, "run", lambda *a, **k: ran.append(a))
    installer.build_cycle(installer.Layout(tmp_path), tmp_path / "release", None)
    out = capsys.readouterr().out
    assert "install: no C compiler here: the cycle is not built ahead of time" in out
    assert ran == []  # nothing was run


def test_a_c_compiler_without_cxx_is_no_toolchain_and_the_install_says_so(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    """gcc without g++ (a Debian guest with gcc and python3-dev only): numba.pycc refuses
    it, so the installer does not try and names what is missing."""
    cc = tmp_path / "cc"
    cc.write_text('#!/bin/sh\n[ "$2" = "c++" ] && exit 1\nexit 0\n')
    cc.chmod(0o755)
    monkeypatch.setattr(installer.shutil, "which", lambda name: str(cc))
    monkeypatch.setattr(installer.Path, "is_file", lambda self: True)  # Python.h "present"
    assert installer.c_compiler() == (str(cc), f"no C++ compiler here ({cc} -x c++ fails; "
                                      "pycc checks for one: g++)")
    installer.build_cycle(installer.Layout(tmp_path), tmp_path / "release", None)
    assert "no C++ compiler here" in capsys.readouterr().out


def test_a_failed_build_leaves_the_install_going(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    monkeypatch.setattr(installer, "c_compiler", lambda: ("/usr/bin/cc", ""))
    monkeypatch.setattr(installer, "run", lambda *a, **k: None)  # setuptools "installed"
    failed = subprocess.CompletedProcess([], 1, stdout="", stderr="pycc: linker error")
    monkeypatch.setattr(installer.subprocess, "run", lambda *a, **k: failed)
    installer.build_cycle(installer.Layout(tmp_path), tmp_path / "release", None)
    out = capsys.readouterr().out
    assert "the ahead-of-time build failed: the cycle is not built ahead of time" in out
    assert "pycc: linker error" in out

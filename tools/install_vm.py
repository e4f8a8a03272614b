"""The install test under a real systemd: tools/install in a Debian 12 VM whose init is
systemd, then the service started against firmware_sim on a vcan bus (docs/deployment.md).

    tools/install-vm [--timeout S] [--keep]

The VM is User-mode Linux (Debian's ``user-mode-linux``: the guest's programs run as host
processes, near native speed, which an emulated VM does not give; its kernel has vcan,
seccomp, cgroups and namespaces, all that the unit's hardening needs). Its disk is a Debian
12 root made once with debootstrap (systemd, udev, python3-venv, iproute2) as an ext4 image
in .install-vm/, used through a copy-on-write file that each run throws away. The boot is
kept minimal on purpose: a shared UML runner is tools/vcan-uml's (issue 17); this tool
needs only the LD_PRELOAD library that lets UML 6.1 run on a CPU with AMX,
tools/uml/xstate_preload.c (built here; ``--preload SO`` takes another).

In the guest (tools/install_vm_guest.sh, started by a unit once the system is up): the
release of tools/release is installed offline with its tools/install; a vcan named can0
(the unit's own device and 80-can0.network, unchanged) with firmware-sim from the installed
venv; the config edited to the bench profile of tools/test-vcan (50 ms, the bench
profile's tolerances) and installed again (the edit must stay); ``systemctl start kneectl``
to READY (warm, then with an empty numba cache: the first boot); ``kneectl status`` as a
member of the group and as another user; ``systemctl stop``; a fault with priority 3 in the
journal; ``systemd-analyze security``; ``tools/install --uninstall``. Prints each check and
the timings; exit 0 when every check passed.
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
STATE = ROOT / ".install-vm"  # git-ignored
BASE_IMAGE = STATE / "debian12.img"
IMAGE_SIZE = "4G"
UML = "/usr/bin/linux.uml"
UML_MODULES = Path("/usr/lib/uml/modules")
PRELOAD_SOURCE = ROOT / "tools" / "uml" / "xstate_preload.c"
GUEST_SCRIPT = ROOT / "tools" / "install_vm_guest.sh"
APT_PACKAGES = ("user-mode-linux", "debootstrap", "e2fsprogs", "gcc")
GUEST_PACKAGES = (
    "systemd",
    "systemd-sysv",
    "udev",
    "dbus",
    "python3",
    "python3-venv",
    "iproute2",
    "kmod",
    "procps",
    # a C compiler (and C++: numba.pycc will not build without), Python's headers:
    # tools/install builds the cycle ahead of time and the service runs it under its own
    # hardening (the no-compiler path: tests/tools/test_install.py)
    "gcc",
    "g++",
    "libc6-dev",
    "python3-dev",
)
BENCH_PERIOD_S = 0.05  # tools/test-vcan's: the bench profile

GUEST_UNIT = """[Unit]
Description=kneectl install test (tools/install-vm)
After=multi-user.target
[Service]
Type=oneshot
ExecStart=/usr/local/sbin/kneectl-vm-test
StandardOutput=journal+console
StandardError=journal+console
TimeoutStartSec=infinity
[Install]
WantedBy=multi-user.target
"""
# mounts the run's share (its host path is on the kernel command line), runs the test
GUEST_RUNNER = """#!/bin/sh
share=$(sed -n 's/.*kneectl.share=\\([^ ]*\\).*/\\1/p' /proc/cmdline)
mkdir -p /mnt/share
mount -t hostfs none /mnt/share -o "$share"
bash /mnt/share/guest.sh /mnt/share > /mnt/share/out/guest.log 2>&1
echo $? > /mnt/share/out/rc
sync
systemctl poweroff --no-block
"""


def say(text: str) -> None:
    print(f"install-vm: {text}", flush=True)


def fail(text: str) -> None:
    print(f"install-vm: error: {text}", file=sys.stderr, flush=True)
    sys.exit(2)


def sh(cmd: list[str | Path], **kwargs: object) -> None:
    args = [str(c) for c in cmd]
    proc = subprocess.run(args, capture_output=True, text=True, **kwargs)  # type: ignore[call-overload]
    if proc.returncode != 0:
        output = (proc.stdout + proc.stderr)[-4000:]
        fail(f"`{' '.join(args[:6])}…` failed ({proc.returncode}):\n{output}")


def apt_install_missing() -> None:
    missing = [
        p
        for p in APT_PACKAGES
        if subprocess.run(
            ["dpkg-query", "-W", "-f=${Status}", p], capture_output=True, text=True
        ).stdout.strip()
        != "install ok installed"
    ]
    if missing:
        say(f"installing Debian's {' '.join(missing)}")
        sh(["apt-get", "update", "-qq"])
        sh(
            ["apt-get", "install", "-y", "-qq", *missing],
            env={**os.environ, "DEBIAN_FRONTEND": "noninteractive"},
        )


def debian_mirror() -> list[str]:
    """This machine's own Debian mirror for bookworm main (its apt sources), else none:
    debootstrap's default."""
    for path in sorted(Path("/etc/apt/sources.list.d").glob("*.sources")):
        for stanza in path.read_text().split("\n\n"):
            fields = dict(re.findall(r"^(\w[\w-]*):\s*(.*)$", stanza, re.M))
            if (
                "bookworm" in fields.get("Suites", "").split()
                and "main" in fields.get("Components", "").split()
            ):
                return [fields["URIs"].split()[0]]
    return []


def recipe_hash() -> str:
    text = json.dumps([GUEST_PACKAGES, GUEST_UNIT, GUEST_RUNNER, IMAGE_SIZE])
    return hashlib.sha256(text.encode()).hexdigest()[:12]


def build_base_image() -> None:
    stamp = STATE / "debian12.recipe"
    if BASE_IMAGE.exists() and stamp.exists() and stamp.read_text() == recipe_hash():
        return
    rootfs = STATE / "rootfs"
    shutil.rmtree(rootfs, ignore_errors=True)
    STATE.mkdir(exist_ok=True)
    say("making the Debian 12 root with debootstrap (once; a few minutes)")
    t0 = time.monotonic()
    sh(
        [
            "nice",
            "-n",
            "10",
            "debootstrap",
            "--variant=minbase",
            f"--include={','.join(GUEST_PACKAGES)}",
            "bookworm",
            rootfs,
            *debian_mirror(),
        ]
    )
    for version in UML_MODULES.iterdir():  # the UML kernel's modules (vcan) in the guest
        shutil.copytree(version, rootfs / "lib/modules" / version.name, symlinks=True)
    (rootfs / "etc/fstab").write_text("/dev/ubda / ext4 defaults 0 1\n")
    (rootfs / "etc/hostname").write_text("kneectl-vm\n")
    sh(["systemd-machine-id-setup", f"--root={rootfs}"])  # not a first boot: no prompts
    (rootfs / "etc/systemd/system/kneectl-vm-test.service").write_text(GUEST_UNIT)
    runner = rootfs / "usr/local/sbin/kneectl-vm-test"
    runner.write_text(GUEST_RUNNER)
    runner.chmod(0o755)
    sh(["systemctl", f"--root={rootfs}", "enable", "kneectl-vm-test.service"])
    sh(
        [
            "systemctl",
            f"--root={rootfs}",
            "mask",
            "getty@tty1.service",
            "serial-getty@.service",
            "apt-daily.timer",
            "apt-daily-upgrade.timer",
        ]
    )
    tmp = BASE_IMAGE.with_suffix(".tmp")
    tmp.unlink(missing_ok=True)
    sh(["mkfs.ext4", "-q", "-L", "root", "-d", rootfs, tmp, IMAGE_SIZE])
    tmp.replace(BASE_IMAGE)
    stamp.write_text(recipe_hash())
    shutil.rmtree(rootfs)
    say(f"base image {BASE_IMAGE.relative_to(ROOT)} made in {time.monotonic() - t0:.0f} s")


def preload_library(given: Path | None) -> Path:
    if given is not None:
        return given
    if not PRELOAD_SOURCE.exists():
        fail(f"{PRELOAD_SOURCE.relative_to(ROOT)} is missing (issue 17's); pass --preload SO")
    out = STATE / "xstate_preload.so"
    if not out.exists() or out.stat().st_mtime < PRELOAD_SOURCE.stat().st_mtime:
        sh(["gcc", "-O2", "-shared", "-fPIC", "-o", out, PRELOAD_SOURCE, "-ldl"])
    return out


def bench_config(out: Path) -> None:
    """etc/kneectl.yaml at the bench profile of tools/test-vcan (its period, timeouts scaled,
    the tolerances of etc/kneectl-bench.yaml), on the exoskeleton's bus name:
    tests/integration/daemon_util.py."""
    os.environ["KNEECTL_TEST_PERIOD_S"] = str(BENCH_PERIOD_S)
    sys.path.insert(0, str(ROOT))
    from tests.integration.daemon_util import daemon_config

    with tempfile.TemporaryDirectory() as tmp:
        edits = {
            "bus.interface": "socketcan",
            "bus.channel": "can0",
            "daemon.socket_group": "kneectl",
        }
        path = daemon_config(Path(tmp), edits)
        shutil.copy(path, out)


def make_release() -> Path:
    say("tools/release (the wheel and the locked wheels, offline in the guest)")
    sh([ROOT / "tools" / "release", "x86_64"])
    found = sorted((ROOT / "dist").glob("kneectl-*-x86_64"))
    if not found:
        fail("tools/release made no dist/kneectl-*-x86_64")
    return found[-1]


def boot(share: Path, preload: Path, timeout_s: float, log: Path) -> tuple[int | None, float]:
    cow = share.parent / "run.cow"
    cow.unlink(missing_ok=True)
    cmd = [
        UML,
        "mem=1536M",
        f"ubd0={cow},{BASE_IMAGE}",
        "root=/dev/ubda",
        "rw",
        "con=null",
        "con0=null,fd:1",
        f"kneectl.share={share}",
        "systemd.show_status=false",
    ]
    t0 = time.monotonic()
    with log.open("wb") as console:
        proc = subprocess.Popen(
            cmd,
            stdin=subprocess.DEVNULL,
            stdout=console,
            stderr=subprocess.STDOUT,
            env={**os.environ, "LD_PRELOAD": str(preload), "TMPDIR": str(share.parent)},
            start_new_session=True,
        )
        try:
            proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
            return None, time.monotonic() - t0
    with contextlib.suppress(ProcessLookupError):  # UML's helper processes
        os.killpg(proc.pid, signal.SIGKILL)
    cow.unlink(missing_ok=True)
    return proc.returncode, time.monotonic() - t0


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--timeout", type=float, default=1200.0, help="seconds for the VM")
    parser.add_argument("--preload", type=Path, help="UML's register-state LD_PRELOAD library")
    parser.add_argument("--keep", action="store_true", help="keep .install-vm/run/")
    args = parser.parse_args()
    if os.geteuid() != 0:
        fail("run it as root (debootstrap, the image, UML's root file system)")
    t0 = time.monotonic()
    apt_install_missing()
    build_base_image()
    preload = preload_library(args.preload)
    run = STATE / "run"
    shutil.rmtree(run, ignore_errors=True)
    share = run / "share"
    (share / "out").mkdir(parents=True)
    shutil.copytree(make_release(), share / "release", symlinks=True)
    shutil.copy(GUEST_SCRIPT, share / "guest.sh")
    bench_config(share / "bench.yaml")
    prepared_s = time.monotonic() - t0
    say(f"booting the VM (UML {UML}, systemd, {BASE_IMAGE.name}); console: {run}/console.log")
    code, vm_s = boot(share, preload, args.timeout, run / "console.log")
    out = share / "out"
    log = out / "guest.log"
    guest_log = log.read_text(errors="replace") if log.exists() else ""
    print(guest_log, end="")
    rc_file = out / "rc"
    if code is None:
        say(f"the VM did not finish within {args.timeout:.0f} s (killed)")
        return 1
    if not rc_file.exists():
        say(f"the guest test left no result (UML exit {code}); see {run}/console.log")
        return 1
    rc = int(rc_file.read_text().strip() or "1")
    passed = len(re.findall(r"^PASS ", guest_log, re.M))
    failed = len(re.findall(r"^FAIL ", guest_log, re.M))
    say(
        f"{passed} passed, {failed} failed; preparation {prepared_s:.0f} s, VM (boot, test, "
        f"power-off) {vm_s:.0f} s, total {time.monotonic() - t0:.0f} s"
    )
    if not args.keep:
        shutil.rmtree(share / "release", ignore_errors=True)
    return 0 if rc == 0 and failed == 0 and passed > 0 else 1


if __name__ == "__main__":
    sys.exit(main())

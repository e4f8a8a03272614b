"""Install kneectl as a systemd service (tools/install; docs/deployment.md).

    tools/install [--root DIR] [--wheel FILE | --wheels DIR] [--no-warm]
    tools/install --rollback [--root DIR]
    tools/install --uninstall [--root DIR]

Run as root, from a checkout or from a release made by tools/release (which brings every
wheel, so that the machine needs no network). What it does, and prints as it goes:

- the ``kneectl`` system user and group, through systemd-sysusers
  (/usr/local/lib/sysusers.d/kneectl.conf);
- a virtual environment /opt/kneectl/releases/<version>-<wheel hash>/ holding the wheel and
  exactly requirements/runtime.lock (every file's hash checked; a version outside the
  wheel's bounds is refused), its .pyc compiled; /opt/kneectl/venv points at it (the
  previous release stays for --rollback; older ones are removed);
- /etc/kneectl/kneectl.yaml: etc/kneectl.yaml on the exoskeleton's bus (socketcan:can0),
  the control socket for the group kneectl. An edited config is never overwritten: the new
  default goes beside it as kneectl.yaml.dist.
  The config in place is checked with the new release;
- the units (kneectl.service, kneectl-vcan0.service for test rigs) in
  /usr/local/lib/systemd/system, 80-can0.network and 80-can0.link in
  /usr/local/lib/systemd/network, /usr/local/bin/kneectl; kneectl.service and
  systemd-networkd enabled (not started);
- the numba cache warmed for this CPU in the unit's cache directory
  (/var/cache/kneectl/numba), as the service's user, so that the first start loads the cycle
  instead of compiling it (not with --root: the cache is for the CPU and the paths it was
  compiled on);
- the cycle built ahead of time into that cache (``python -m kneectl.daemon.aot build``,
  as the service's user), so that the daemon runs it without importing numba and starts in
  about half the time. The build needs a C compiler on this machine and setuptools, which
  is installed from requirements/build.lock for the build only, not into the venv. Without
  a C compiler it is skipped, said so, and the daemon runs numba's cycle (kneectl run
  --cycle auto).

``--root DIR`` installs into a staging root (tests, image builds): the same tree under DIR,
the venv's scripts naming their real paths, the user created when DIR has an /etc/passwd
(else at the image's first boot, by systemd-sysusers.service), nothing started or warmed.
``--uninstall`` removes the program, the units and the cache; it keeps /etc/kneectl (the
configs), /var/lib/kneectl (telemetry and the fault latch: the unit's StateDirectory) and
the user and group (files in /var/lib/kneectl are theirs).
"""

from __future__ import annotations

import argparse
import hashlib
import os
import re
import shutil
import subprocess
import sys
import tempfile
import zipfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
USER = "kneectl"
PREFIX = Path("/opt/kneectl")
RELEASES = PREFIX / "releases"
VENV = PREFIX / "venv"  # a symlink to the current release
ETC = Path("/etc/kneectl")
CONFIG = ETC / "kneectl.yaml"
SHIPPED_CONFIG = PREFIX / "shipped-kneectl.yaml"  # the default last installed, to tell edits
STATE = Path("/var/lib/kneectl")  # StateDirectory=kneectl: telemetry, the fault latch
CACHE = Path("/var/cache/kneectl")  # CacheDirectory=kneectl
NUMBA_CACHE = CACHE / "numba"
UNIT_DIR = Path("/usr/local/lib/systemd/system")
SYSTEMD_UNIT_DIRS = (Path("/usr/lib/systemd/system"), Path("/lib/systemd/system"))
NETWORK_DIR = Path("/usr/local/lib/systemd/network")
SYSUSERS = Path("/usr/local/lib/sysusers.d/kneectl.conf")
BIN_LINK = Path("/usr/local/bin/kneectl")
UNITS = ("kneectl.service", "kneectl-vcan0.service")
NETWORK_FILES = ("80-can0.network", "80-can0.link")
DOCS = ("deployment.md", "daemon.md")  # the unit's Documentation=
SYSUSERS_LINE = f'u {USER} - "kneectl control daemon" {STATE} /usr/sbin/nologin\n'
# etc/kneectl.yaml is the development default; on the exoskeleton: its CAN bus, and the
# control socket open to the group kneectl (the server refuses other users)
PRODUCTION = {
    ("bus", "interface"): "socketcan",
    ("bus", "channel"): "can0",
    ("daemon", "socket_group"): USER,
}
KEEP_RELEASES = 2  # the current one and the one --rollback returns to


class InstallError(RuntimeError):
    """The install cannot go on; the message says why and what to do."""


def say(text: str) -> None:
    print(f"install: {text}", flush=True)


def run(cmd: Sequence[str | Path], **kwargs: object) -> None:
    args = [str(c) for c in cmd]
    proc = subprocess.run(args, text=True, capture_output=True, **kwargs)  # type: ignore[call-overload]
    if proc.returncode != 0:
        raise InstallError(
            f"`{' '.join(args)}` failed with {proc.returncode}:\n{proc.stdout}{proc.stderr}"
        )


@dataclass(frozen=True)
class Layout:
    """The target paths, under ``root`` (/ for a real install)."""

    root: Path

    def __call__(self, path: Path) -> Path:
        return self.root / path.relative_to("/")

    @property
    def live(self) -> bool:
        return self.root == Path("/")


# --- the wheel and the lock -----------------------------------------------------------------


def sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def wheel_version(wheel: Path) -> str:
    with zipfile.ZipFile(wheel) as z:
        name = next(n for n in z.namelist() if n.endswith(".dist-info/METADATA"))
        for line in z.read(name).decode().splitlines():
            if line.startswith("Version:"):
                return line.split(":", 1)[1].strip()
    raise InstallError(f"{wheel}: no Version in its metadata")


def build_wheel(out: Path) -> Path:
    """The checkout's wheel, built with the locked build backend in a throw-away venv."""
    lock = ROOT / "requirements" / "build.lock"
    env_dir = out / "build-venv"
    say(f"building the wheel of {ROOT} (setuptools from {lock.relative_to(ROOT)})")
    run([sys.executable, "-m", "venv", env_dir])
    py = env_dir / "bin" / "python"
    run([py, "-m", "pip", "install", "--quiet", "--require-hashes", "-r", lock])
    # the zip's time stamps from the last commit: the same source makes the same wheel
    # (the release's name has its hash), so installing it again changes nothing
    env = {**os.environ, "SOURCE_DATE_EPOCH": source_date_epoch()}
    run(
        [py, "-m", "pip", "wheel", "--quiet", "--no-deps", "--no-build-isolation", "-w", out, ROOT],
        env=env,
    )
    wheels = sorted(out.glob("kneectl-*.whl"))
    if not wheels:
        raise InstallError(f"pip wheel made no kneectl wheel in {out}")
    return wheels[-1]


def source_date_epoch() -> str:
    proc = subprocess.run(
        ["git", "-C", str(ROOT), "log", "-1", "--format=%ct"], capture_output=True, text=True
    )
    stamp = proc.stdout.strip()
    return stamp if proc.returncode == 0 and stamp.isdigit() else "315532800"  # 1980-01-01


def find_wheel(wheel: Path | None, wheels: Path | None, scratch: Path) -> Path:
    if wheel is not None:
        return wheel
    if wheels is None:
        return build_wheel(scratch)
    found = sorted(wheels.glob("kneectl-*.whl"))
    if len(found) != 1:
        raise InstallError(f"{wheels}: expected one kneectl-*.whl, found {len(found)}")
    return found[0]


def requirements_with_wheel(lock: Path, wheel: Path, out: Path) -> Path:
    """The lock plus the wheel itself (by its hash): pip resolves both in one go, so a lock
    that pins a version outside the wheel's bounds is refused."""
    text = lock.read_text()
    text += f"\nkneectl @ {wheel.resolve().as_uri()} --hash=sha256:{sha256(wheel)}\n"
    path = out / "install.txt"
    path.write_text(text)
    return path


def relocate_scripts(staged: Path, real: Path) -> int:
    """A venv made under a staging root names the staging path in its scripts: name the
    real one. Returns the number of files changed."""
    changed = 0
    for path in (staged / "bin").iterdir():
        if path.is_symlink() or not path.is_file():
            continue
        data = path.read_bytes()
        if str(staged).encode() in data:
            path.write_bytes(data.replace(str(staged).encode(), str(real).encode()))
            changed += 1
    cfg = staged / "pyvenv.cfg"
    text = cfg.read_text()
    if str(staged) in text:
        cfg.write_text(text.replace(str(staged), str(real)))
    return changed


def install_release(
    at: Layout, wheel: Path, wheels: Path | None, lock: Path, scratch: Path
) -> Path:
    """The release's venv (made once per wheel), /opt/kneectl/venv pointed at it."""
    version = wheel_version(wheel)
    name = f"{version}-{sha256(wheel)[:12]}"
    real = RELEASES / name
    staged = at(real)
    if (staged / "bin" / "kneectl").exists():
        say(f"release {name} is installed already: {real}")
    else:
        if staged.exists():
            shutil.rmtree(staged)  # a half-made one
        say(f"creating {real} (python {sys.version.split()[0]}, {sys.executable})")
        run([sys.executable, "-m", "venv", staged])
        py = staged / "bin" / "python"
        source = ["--no-index", "--find-links", str(wheels)] if wheels else []
        reqs = requirements_with_wheel(lock, wheel, scratch)
        count = sum(1 for line in lock.read_text().splitlines() if re.match(r"^[a-z].*==", line))
        say(
            f"installing {wheel.name} and {lock.name} ({count} packages, every hash checked"
            + (f", offline from {wheels}" if wheels else "")
            + ")"
        )
        # not --quiet: when the lock and the wheel's bounds disagree, pip's explanation of
        # the conflict is in its ordinary output (shown when the install fails)
        pip: list[str | Path] = [py, "-m", "pip", "install", "--no-compile", "--require-hashes"]
        run([*pip, *source, "-r", reqs])
        run([py, "-m", "pip", "check"])
        # the venv's own setuptools (ensurepip's) is not in the lock: the daemon never uses
        # it, and its .pth hook would run at every start
        run([py, "-m", "pip", "uninstall", "--quiet", "--yes", "setuptools"])
        site = next((staged / "lib").glob("python3*/site-packages"))
        # byte-code compiled as if at the real path (tracebacks name it); the service cannot
        # write it later (ProtectSystem=strict), and without it every start parses the sources
        run([py, "-m", "compileall", "-q", "-f", "-j", "0", "-s", staged, "-p", real, site])
        if not at.live:
            say(
                f"scripts of {real}/bin relocated from the staging root: "
                f"{relocate_scripts(staged, real)} files"
            )
    link = at(VENV)
    tmp_link = link.with_name(".venv-new")
    tmp_link.unlink(missing_ok=True)
    tmp_link.symlink_to(Path("releases") / name)  # relative: right under a staging root too
    tmp_link.replace(link)
    say(f"{VENV} -> releases/{name}")
    prune_releases(at, keep=name)
    return real


def releases_by_age(at: Layout) -> list[Path]:
    base = at(RELEASES)
    if not base.is_dir():
        return []
    return sorted((p for p in base.iterdir() if p.is_dir()), key=lambda p: p.stat().st_mtime)


def prune_releases(at: Layout, keep: str) -> None:
    old = [p for p in releases_by_age(at) if p.name != keep]
    for path in old[: max(0, len(old) - (KEEP_RELEASES - 1))]:
        shutil.rmtree(path)
        say(f"removed the old release {RELEASES / path.name}")
    os.utime(at(RELEASES / keep))  # the current one is the newest


# --- the config ------------------------------------------------------------------------------


def production_config(source: Path) -> str:
    """etc/kneectl.yaml, comments and all, with PRODUCTION's values."""
    text = source.read_text()
    for (section, key), value in PRODUCTION.items():
        match = re.search(rf"^{section}:.*\n((?:[ #].*\n|\n)*)", text, re.M)
        if not match:
            raise InstallError(f"{source}: no {section}: section")
        body, n = re.subn(
            rf"^(  {key}:[ \t]*)(\S+|\"\")", rf"\g<1>{value}", match.group(1), count=1, flags=re.M
        )
        if n != 1:
            raise InstallError(f"{source}: no {section}.{key} to set")
        text = text[: match.start(1)] + body + text[match.end(1) :]
    return text


def install_config(at: Layout, default: str) -> None:
    target, shipped = at(CONFIG), at(SHIPPED_CONFIG)
    target.parent.mkdir(parents=True, exist_ok=True)
    target.parent.chmod(0o755)
    if not target.exists():
        target.write_text(default)
        say(f"{CONFIG}: installed (bus socketcan:can0, socket group {USER})")
    elif target.read_text() == default:
        say(f"{CONFIG}: already the default")
    elif shipped.exists() and target.read_text() == shipped.read_text():
        target.write_text(default)
        say(f"{CONFIG}: not edited since the last install: replaced by the new default")
    else:
        dist = target.with_name(target.name + ".dist")
        dist.write_text(default)
        say(
            f"{CONFIG}: edited here, kept; the new default is beside it: {CONFIG}.dist "
            f"(compare: diff -u {CONFIG} {CONFIG}.dist)"
        )
    target.chmod(0o644)
    shipped.write_text(default)


def check_config(at: Layout, release: Path) -> None:
    """The config in place, loaded by the release that will run it."""
    py = at(release) / "bin" / "python"
    code = "import sys; from kneectl.config import load_config; load_config(sys.argv[1])"
    proc = subprocess.run([str(py), "-c", code, str(at(CONFIG))], capture_output=True, text=True)
    if proc.returncode != 0:
        say(f"WARNING: {CONFIG} is refused by this release: {proc.stderr.strip()[-500:]}")
        say("         the daemon will not start until it is fixed")
    else:
        say(f"{CONFIG}: accepted by this release")


# --- systemd ---------------------------------------------------------------------------------


def install_file(at: Layout, source: Path, target: Path, text: str | None = None) -> None:
    path = at(target)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(source.read_text() if text is None else text)
    path.chmod(0o644)
    say(f"{target}")


def systemd_running(at: Layout) -> bool:
    return at.live and Path("/run/systemd/system").is_dir()


def systemctl(at: Layout, *args: str) -> None:
    root = [] if at.live else [f"--root={at.root}"]
    run(["systemctl", *root, *args])


def create_user(at: Layout) -> None:
    install_file(at, Path(), SYSUSERS, SYSUSERS_LINE)
    if not at.live and not at(Path("/etc/passwd")).exists():
        say(f"user {USER}: made by systemd-sysusers at the first boot of this root")
        return
    root = [] if at.live else [f"--root={at.root}"]
    run(["systemd-sysusers", *root, at(SYSUSERS)])
    say(f"system user and group {USER}: present")


def owned_dir(at: Layout, path: Path, mode: int) -> None:
    target = at(path)
    target.mkdir(parents=True, exist_ok=True)
    target.chmod(mode)
    if os.geteuid() == 0 and (at.live or at(Path("/etc/passwd")).exists()):
        import pwd

        if at.live:
            entry = pwd.getpwnam(USER)
            uid, gid = entry.pw_uid, entry.pw_gid
        else:  # the staging root's own passwd, not this machine's
            uid, gid = passwd_ids(at(Path("/etc/passwd")))
        os.chown(target, uid, gid)


def passwd_ids(passwd: Path) -> tuple[int, int]:
    for line in passwd.read_text().splitlines():
        fields = line.split(":")
        if fields[0] == USER:
            return int(fields[2]), int(fields[3])
    raise InstallError(f"{passwd}: no user {USER}")


def warm_cache(at: Layout, release: Path) -> None:
    owned_dir(at, CACHE, 0o750)
    owned_dir(at, NUMBA_CACHE, 0o750)
    say(f"warming the numba cache for this CPU in {NUMBA_CACHE} as {USER} (a compile: 15 s+)")
    proc = subprocess.run(
        [
            "runuser",
            "-u",
            USER,
            "--",
            "env",
            f"NUMBA_CACHE_DIR={NUMBA_CACHE}",
            "PYTHONDONTWRITEBYTECODE=1",
            str(release / "bin" / "python"),
            "-m",
            "kneectl.warm",
            "--config",
            str(CONFIG),
        ],
        capture_output=True,
        text=True,
        cwd="/",
    )
    if proc.returncode != 0:
        raise InstallError(f"warming the numba cache failed:\n{proc.stdout}{proc.stderr}")
    say(proc.stdout.strip())


NO_BUILD = ("the cycle is not built ahead of time: the daemon runs numba's (start-up "
            "~0.7 s instead of ~0.35 s, docs/deployment.md)")


def c_compiler() -> tuple[str | None, str]:
    """The C compiler the ahead-of-time build would use (numba.pycc: setuptools'), and what
    it lacks ("" when nothing): pycc compiles a C file against this python's Python.h."""
    import sysconfig

    named = (sysconfig.get_config_var("CC") or "cc").split()[0]
    compiler = shutil.which(named) or shutil.which("cc")
    if compiler is None:
        return None, "no C compiler here"
    headers = Path(sysconfig.get_path("include")) / "Python.h"
    if not headers.is_file():
        return compiler, f"no {headers} here (python3-dev)"
    if not compiles_cxx(compiler):
        return compiler, f"no C++ compiler here ({compiler} -x c++ fails; pycc checks for one: g++)"
    return compiler, ""


def compiles_cxx(compiler: str) -> bool:
    """Whether ``compiler`` compiles C++: numba.pycc refuses to build unless the compiler
    takes a .cxx file too (gcc without g++ does not: no cc1plus)."""
    try:
        proc = subprocess.run([compiler, "-x", "c++", "-fsyntax-only", "-"],
                              input="int main(void) { return 0; }\n", capture_output=True,
                              text=True, timeout=120)  # fmt: skip
    except (OSError, subprocess.TimeoutExpired):
        return False
    return proc.returncode == 0


def build_cycle(at: Layout, release: Path, wheels: Path | None) -> None:
    """The cycle built ahead of time into the numba cache, as the service's user. Without a
    toolchain, or when the build fails, the install goes on and says so: numba's cycle is
    the same cycle."""
    compiler, missing = c_compiler()
    if missing:
        say(f"{missing}: {NO_BUILD}")
        return
    lock = ROOT / "requirements" / "build.lock"
    if not lock.is_file():  # a release made before it shipped the build lock
        say(f"no {lock.relative_to(ROOT)} in this release: {NO_BUILD}")
        return
    with tempfile.TemporaryDirectory(prefix="kneectl-pycc-") as tmp:
        tools = Path(tmp) / "site"
        source = ["--no-index", "--find-links", str(wheels)] if wheels else []
        try:
            run([release / "bin" / "python", "-m", "pip", "install", "--quiet", "--no-compile",
                 "--require-hashes", "--target", tools, *source, "-r", lock])
        except InstallError as exc:
            say(f"setuptools for the build could not be installed: {NO_BUILD}\n{exc}")
            return
        for path in (Path(tmp), *Path(tmp).rglob("*")):  # readable by the service's user
            path.chmod(0o755 if path.is_dir() else 0o644)
        say(f"building the cycle ahead of time in {NUMBA_CACHE} as {USER} ({compiler}, "
            f"setuptools from {lock.relative_to(ROOT)} for the build only)")
        proc = subprocess.run(
            ["runuser", "-u", USER, "--", "env", f"NUMBA_CACHE_DIR={NUMBA_CACHE}",
             f"PYTHONPATH={tools}", "PYTHONDONTWRITEBYTECODE=1",
             str(release / "bin" / "python"), "-m", "kneectl.daemon.aot", "build",
             "--config", str(CONFIG)],
            capture_output=True, text=True, cwd="/",
        )  # fmt: skip
    if proc.returncode != 0:
        say(f"the ahead-of-time build failed: {NO_BUILD}\n{proc.stdout}{proc.stderr[-2000:]}")
        return
    say(f"the cycle built ahead of time: {proc.stdout.strip()}")


def install(at: Layout, wheel: Path | None, wheels: Path | None, warm: bool) -> None:
    lock = ROOT / "requirements" / "runtime.lock"
    with tempfile.TemporaryDirectory(prefix="kneectl-install-") as tmp:
        scratch = Path(tmp)
        wheel = find_wheel(wheel, wheels, scratch)
        create_user(at)
        at(PREFIX).mkdir(parents=True, exist_ok=True)
        at(RELEASES).mkdir(parents=True, exist_ok=True)
        release = install_release(at, wheel, wheels, lock, scratch)
    install_config(at, production_config(ROOT / "etc" / "kneectl.yaml"))
    check_config(at, release)
    for unit in UNITS:
        install_file(at, ROOT / "systemd" / unit, UNIT_DIR / unit)
    for name in NETWORK_FILES:
        install_file(at, ROOT / "systemd" / name, NETWORK_DIR / name)
    for name in DOCS:
        install_file(at, ROOT / "docs" / name, PREFIX / "docs" / name)
    link = at(BIN_LINK)
    link.parent.mkdir(parents=True, exist_ok=True)
    link.unlink(missing_ok=True)
    link.symlink_to(VENV / "bin" / "kneectl")
    say(f"{BIN_LINK} -> {VENV}/bin/kneectl")
    owned_dir(at, STATE, 0o750)
    if systemd_running(at):
        systemctl(at, "daemon-reload")
    units = ["kneectl.service"]
    if any(at(d / "systemd-networkd.service").exists() for d in SYSTEMD_UNIT_DIRS):
        units.append("systemd-networkd.service")  # it brings can0 up (80-can0.network)
    else:
        say("no systemd-networkd in this root: can0 must be brought up otherwise")
    systemctl(at, "enable", *units)
    say(f"enabled {' and '.join(units)} (started at the next boot)")
    if warm and at.live:
        warm_cache(at, release)
        build_cycle(at, release, wheels)
    elif warm:
        say("numba cache not warmed under --root: the first start compiles the cycle")
    say("done. Next: members of the group kneectl may use `kneectl status` etc.")
    say("      (usermod -aG kneectl NAME); start it with `systemctl start kneectl`")
    if systemd_running(at) and service_active():
        say("kneectl is running the previous release: `systemctl restart kneectl` to upgrade")


def service_active() -> bool:
    proc = subprocess.run(["systemctl", "is-active", "--quiet", "kneectl.service"])
    return proc.returncode == 0


def rollback(at: Layout) -> None:
    link = at(VENV)
    current = os.readlink(link) if link.is_symlink() else ""
    others = [p for p in releases_by_age(at) if Path("releases") / p.name != Path(current)]
    if not others:
        raise InstallError(f"no release to roll back to in {RELEASES}")
    previous = others[-1]
    tmp_link = link.with_name(".venv-new")
    tmp_link.unlink(missing_ok=True)
    tmp_link.symlink_to(Path("releases") / previous.name)
    tmp_link.replace(link)
    os.utime(previous)
    say(f"{VENV} -> releases/{previous.name} (was {current})")
    if systemd_running(at) and service_active():
        run(["systemctl", "restart", "kneectl.service"])
        say("restarted kneectl.service")


def uninstall(at: Layout) -> None:
    if systemd_running(at):
        subprocess.run(["systemctl", "disable", "--now", "kneectl.service"], capture_output=True)
        say("stopped and disabled kneectl.service")
    elif at(UNIT_DIR / "kneectl.service").exists():
        subprocess.run(
            ["systemctl", f"--root={at.root}", "disable", "kneectl.service"], capture_output=True
        )
    for path in (
        *(UNIT_DIR / u for u in UNITS),
        *(NETWORK_DIR / n for n in NETWORK_FILES),
        SYSUSERS,
        BIN_LINK,
    ):
        target = at(path)
        if target.exists() or target.is_symlink():
            target.unlink()
            say(f"removed {path}")
    for path in (PREFIX, CACHE):
        if at(path).exists():
            shutil.rmtree(at(path))
            say(f"removed {path}")
    if systemd_running(at):
        run(["systemctl", "daemon-reload"])
    say(f"kept {ETC} (configs), {STATE} (telemetry, the fault latch) and the user {USER}")


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="tools/install", description=__doc__.splitlines()[0])
    parser.add_argument("--root", type=Path, default=Path("/"), help="a staging root")
    parser.add_argument(
        "--wheels", type=Path, help="install offline from the wheels here (a release's)"
    )
    parser.add_argument("--wheel", type=Path, help="this kneectl wheel (default: build one)")
    parser.add_argument("--no-warm", action="store_true", help="leave the numba cache cold")
    action = parser.add_mutually_exclusive_group()
    action.add_argument("--uninstall", action="store_true")
    action.add_argument("--rollback", action="store_true", help="back to the previous release")
    args = parser.parse_args(argv)
    at = Layout(args.root.resolve())
    if at.live and os.geteuid() != 0:
        print(
            "tools/install: run it as root (or with --root DIR for a staging root)", file=sys.stderr
        )
        return 2
    wheels = args.wheels
    if wheels is None and (ROOT / "wheels").is_dir():
        wheels = ROOT / "wheels"  # a release made by tools/release
    try:
        if args.uninstall:
            uninstall(at)
        elif args.rollback:
            rollback(at)
        else:
            wheel = args.wheel.resolve() if args.wheel else None
            install(at, wheel, wheels.resolve() if wheels else None, warm=not args.no_warm)
    except InstallError as exc:
        print(f"tools/install: {exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())

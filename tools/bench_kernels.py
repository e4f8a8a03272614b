#!/usr/bin/env python3
"""Benchmark of the fused controller step against the numpy reference and pure Python.

    .venv/bin/python tools/bench_kernels.py [--config FILE] [--calls N] [--baseline DIR]

Measured in one run, on the configured network size:

* per-call time of the jitted ``control_step`` (each call timed on its own with
  perf_counter_ns; the cost of an empty timing pair, measured the same way, is reported
  and subtracted), and of a jitted no-op taking the same seven arguments (the price of the
  call itself);
* the numpy reference of tests/kneectl/control/reference_step.py, and the kernel's own
  Python source run by CPython (``control_step.py_func``), on the same inputs;
* Python allocations of one step and of 10⁵ steps (kneectl/allocations.py);
* first-run compile time (fresh numba cache) and warm-cache start-up time, each in a new
  interpreter;
* with ``--baseline DIR`` (another checkout, e.g. main's), the fused step of that tree and of
  this one, each timed the same way in its own interpreter, alternately, three rounds each,
  so that the two are compared in the same run on the same machine load. DIR's numba cache
  goes to a temporary directory: nothing is written into DIR.

Prints a markdown report on stdout.
"""

from __future__ import annotations

import argparse
import gc
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from numba import njit

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from kneectl.allocations import AllocationReport, measure_allocations  # noqa: E402
from kneectl.config import Config, load_config  # noqa: E402
from kneectl.control import kernel as K  # noqa: E402
from kneectl.control import trajectory as tr  # noqa: E402
from tests.kneectl.control.test_kernel import reference_for  # noqa: E402


@njit(cache=True)
def _noop(p, traj, inputs, state, w, basis, out):  # type: ignore[no-untyped-def]
    return None


def percentiles(samples_ns: np.ndarray) -> dict[str, float]:
    return {
        "median": float(np.median(samples_ns)),
        "p99": float(np.percentile(samples_ns, 99)),
        "p99.9": float(np.percentile(samples_ns, 99.9)),
    }


def time_each(call, args_list, repeats: int) -> np.ndarray:  # type: ignore[no-untyped-def]
    """Time each call on its own; GC off so a collection never lands inside a sample."""
    samples = np.empty(repeats, dtype=np.int64)
    clock = time.perf_counter_ns
    n = len(args_list)
    gc.disable()
    try:
        for i in range(repeats):
            a = args_list[i % n]
            t0 = clock()
            call(*a)
            samples[i] = clock() - t0
    finally:
        gc.enable()
    return samples


def empty_pair_ns(repeats: int) -> np.ndarray:
    samples = np.empty(repeats, dtype=np.int64)
    clock = time.perf_counter_ns
    for i in range(repeats):
        t0 = clock()
        samples[i] = clock() - t0
    return samples


def make_inputs(cfg: Config, count: int) -> tuple[list[tuple[float, float, float]], np.ndarray]:
    """Closed-loop-like states along a gait: (t, x1, x2) near the desired trajectory."""
    rng = np.random.default_rng(1)
    traj = tr.new_trajectory()
    tr.set_gait(traj, tr.gait_shape(cfg.trajectory.gait), 0.0, 2.8)
    desired = np.zeros(3)
    states = []
    for k in range(count):
        t = k * cfg.loop.period_s
        tr.evaluate(traj, t, desired)
        states.append((t, desired[0] + rng.normal(0, 0.002), desired[1] + rng.normal(0, 0.01)))
    return states, traj


def allocations(cfg: Config, steps: int) -> AllocationReport:
    """What fused steps allocate (the inputs array is rewritten in place by the daemon's
    decoder, so here it simply stays the same)."""
    ctl = K.ControllerArrays(cfg)
    traj = tr.new_trajectory()
    tr.set_gait(traj, tr.gait_shape(cfg.trajectory.gait), 0.0, 2.8)
    ctl.inputs[:] = (0.5, 0.2, 0.3)
    step = K.control_step
    args = (ctl.p, traj, ctl.inputs, ctl.state, ctl.w, ctl.basis, ctl.out)
    return measure_allocations(lambda: step(*args), steps)


STARTUP_SNIPPET = """
import time
t0 = time.perf_counter()
from kneectl.config import load_config
from kneectl.control import kernel as K
from kneectl.control import trajectory as tr
cfg = load_config()
ctl = K.ControllerArrays(cfg)
traj = tr.new_trajectory()
t1 = time.perf_counter()
K.control_step(ctl.p, traj, ctl.inputs, ctl.state, ctl.w, ctl.basis, ctl.out)
t2 = time.perf_counter()
print(f"{t1 - t0:.3f} {t2 - t1:.3f}")
"""


def startup_times() -> tuple[tuple[float, float], tuple[float, float]]:
    """(import s, first call s) with an empty numba cache, then again with it warm."""
    with tempfile.TemporaryDirectory() as cache:
        env = dict(os.environ, NUMBA_CACHE_DIR=cache)
        results = []
        for _ in range(2):
            proc = subprocess.run([sys.executable, "-c", STARTUP_SNIPPET], env=env, cwd=ROOT,
                                  capture_output=True, text=True, check=True)
            a, b = proc.stdout.split()
            results.append((float(a), float(b)))
    return results[0], results[1]


# The fused step of a checkout, timed alone: run with that checkout as the working directory
# (its own kneectl and etc/kneectl.yaml). Prints median, p99, p99.9 in ns, the empty timing
# pair subtracted. Closed-loop-like inputs as make_inputs() makes them.
ROUND_SNIPPET = """
import gc, sys, time
import numpy as np
from kneectl.config import load_config
from kneectl.control import kernel as K
from kneectl.control import trajectory as tr
cfg = load_config()
calls = int(sys.argv[1])
rng = np.random.default_rng(1)
traj = tr.new_trajectory()
tr.set_gait(traj, tr.gait_shape(cfg.trajectory.gait), 0.0, 2.8)
desired = np.zeros(3)
ctl = K.ControllerArrays(cfg)
args = []
for k in range(2800):
    t = k * cfg.loop.period_s
    tr.evaluate(traj, t, desired)
    x = np.array([t, desired[0] + rng.normal(0, 0.002), desired[1] + rng.normal(0, 0.01)])
    args.append((ctl.p, traj, x, ctl.state, ctl.w, ctl.basis, ctl.out))
K.control_step(*args[0])
clock = time.perf_counter_ns
pair = np.empty(calls, dtype=np.int64)
for i in range(calls):
    t0 = clock()
    pair[i] = clock() - t0
samples = np.empty(calls, dtype=np.int64)
step = K.control_step
gc.disable()
for i in range(calls):
    a = args[i % 2800]
    t0 = clock()
    step(*a)
    samples[i] = clock() - t0
gc.enable()
s = samples - float(np.median(pair))
print(float(np.median(s)), float(np.percentile(s, 99)), float(np.percentile(s, 99.9)))
"""


def _round(tree: Path, calls: int, cache_dir: str) -> tuple[float, float, float]:
    python = tree / ".venv" / "bin" / "python"
    env = dict(os.environ, NUMBA_CACHE_DIR=cache_dir, PYTHONPATH=str(tree))
    env.pop("KNEECTL_CONFIG", None)
    proc = subprocess.run(
        [str(python) if python.exists() else sys.executable, "-c", ROUND_SNIPPET, str(calls)],
        cwd=tree, env=env, capture_output=True, text=True, check=True,
    )
    median, p99, p999 = (float(v) for v in proc.stdout.split())
    return median, p99, p999


def compare_with_baseline(baseline: Path, calls: int) -> None:
    """Print the fused step of ``baseline`` and of this tree, alternately, 3 rounds each."""
    trees = (("baseline " + str(baseline), baseline), ("this tree " + str(ROOT), ROOT))
    rounds: dict[str, list[tuple[float, float, float]]] = {name: [] for name, _ in trees}
    with tempfile.TemporaryDirectory() as base_cache, tempfile.TemporaryDirectory() as own_cache:
        caches = {baseline: base_cache, ROOT: own_cache}
        for _name, tree in trees:  # compile both first, untimed
            _round(tree, 1000, caches[tree])
        for _ in range(3):
            for name, tree in trees:
                rounds[name].append(_round(tree, calls, caches[tree]))
    load = Path("/proc/loadavg").read_text().split()[:3] if Path("/proc/loadavg").exists() else []
    print(f"\n## Fused step against a baseline, same run ({calls} calls a round; "
          f"load average after: {' '.join(load)})\n")
    print("| tree | round medians, µs | median of rounds, µs | p99 (round of the median), µs |")
    print("|---|---|---|---|")
    for name, results in rounds.items():
        medians = [r[0] for r in results]
        middle = sorted(range(3), key=lambda i: medians[i])[1]
        print(f"| {name} | {', '.join(f'{m / 1000:.3f}' for m in medians)} | "
              f"{medians[middle] / 1000:.3f} | {results[middle][1] / 1000:.3f} |")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    parser.add_argument("--config", type=Path)
    parser.add_argument("--calls", type=int, default=100_000)
    parser.add_argument("--baseline", type=Path,
                        help="another checkout whose fused step to time in the same run")
    args = parser.parse_args()
    cfg = load_config(args.config)
    calls = args.calls

    cold, warm = startup_times()

    states, traj = make_inputs(cfg, 2800)
    ctl = K.ControllerArrays(cfg)
    step_args = [(ctl.p, traj, np.array(s), ctl.state, ctl.w, ctl.basis, ctl.out)
                 for s in states]
    K.control_step(*step_args[0])
    _noop(*step_args[0])

    empty = empty_pair_ns(calls)
    overhead_ns = float(np.median(empty))
    fused = time_each(K.control_step, step_args, calls)
    noop = time_each(_noop, step_args, calls)

    # the numpy reference and pure Python on the same inputs, fewer calls (they are slow)
    ref = reference_for(cfg, ctl)
    desired = np.zeros(3)
    ref_args = []
    for t, x1, x2 in states:
        tr.evaluate(traj, t, desired)
        ref_args.append((x1, x2, float(desired[0]), float(desired[1]), float(desired[2])))
    reference = time_each(ref.step, ref_args, min(calls, 20_000))
    ctl_py = K.ControllerArrays(cfg)
    py_args = [(ctl_py.p, traj, np.array(s), ctl_py.state, ctl_py.w, ctl_py.basis, ctl_py.out)
               for s in states]
    pure = time_each(K.control_step.py_func, py_args, min(calls, 5_000))  # type: ignore[attr-defined]

    alloc = allocations(cfg, 100_000)
    noop_args = (ctl.p, traj, ctl.inputs, ctl.state, ctl.w, ctl.basis, ctl.out)
    alloc_noop = measure_allocations(lambda: _noop(*noop_args), 1000)

    def row(name: str, samples: np.ndarray, subtract: bool = True) -> str:
        st = percentiles(samples - (overhead_ns if subtract else 0.0))
        return (f"| {name} | {len(samples)} | {st['median'] / 1000:.3f} | "
                f"{st['p99'] / 1000:.3f} | {st['p99.9'] / 1000:.3f} |")

    fused_median = float(np.median(fused)) - overhead_ns
    na, nv, nl = ctl.shape
    print(f"## Fused controller step ({ctl.node_count} RBF nodes: {na} angle × {nv} velocity "
          f"× {nl} acceleration centres, {(2 * K.RBF_WINDOW + 1) ** 3} evaluated per step)\n")
    print(f"Machine: {platform.node()}, {platform.processor() or platform.machine()}, "
          f"{os.cpu_count()} CPUs, Python {platform.python_version()}, "
          f"numpy {np.__version__}, numba {__import__('numba').__version__}.")
    extra = f" --baseline {args.baseline}" if args.baseline is not None else ""
    print(f"Command: `.venv/bin/python tools/bench_kernels.py --calls {calls}{extra}`\n")
    print("Per call, µs (each call timed alone; the median empty timing pair, "
          f"{overhead_ns:.0f} ns, subtracted):\n")
    print("| implementation | calls | median | p99 | p99.9 |")
    print("|---|---|---|---|---|")
    print(row("numba fused step (`control_step`)", fused))
    print(row("numba no-op, same 7 arguments (call cost)", noop))
    print(row("numpy reference (tests/…/reference_step.py)", reference))
    print(row("pure Python (`control_step.py_func`)", pure))
    print()
    print(f"- fused vs numpy: {(float(np.median(reference)) - overhead_ns) / fused_median:.0f}× "
          f"faster; vs pure Python: {(float(np.median(pure)) - overhead_ns) / fused_median:.0f}×")
    print(f"- Python allocations (kneectl/allocations.py): one step "
          f"{alloc.bytes_in_one_call} bytes transient beyond an empty call, the jitted no-op "
          f"with the same 7 arrays {alloc_noop.bytes_in_one_call} bytes (numba boxing the "
          f"arguments); {alloc.calls} steps beyond one: peak +{alloc.peak_growth_bytes} bytes, "
          f"{alloc.blocks_kept} blocks kept, {alloc.gc_tracked_objects} GC-tracked objects")
    print(f"- start-up, fresh numba cache: import {cold[0]:.2f} s, first call (compile) "
          f"{cold[1]:.2f} s; warm cache: import {warm[0]:.2f} s, first call {warm[1]:.3f} s")
    if args.baseline is not None:
        compare_with_baseline(args.baseline.resolve(), calls)
    return 0


if __name__ == "__main__":
    sys.exit(main())

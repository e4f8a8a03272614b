"""Which CPU firmware_sim's cycle may be pinned to, and the one it shares with the master's.

A real drive answers every SYNC whatever the host does. On a VM the hypervisor stops one vCPU
at a time for 5-20 ms, a few dozen times an hour and sometimes several times in 100 ms: with
the simulator on a CPU of its own, each such stop is a drive that goes silent while the
master runs on, which no firmware does, and a burst of them filled the bench profile's
PDO-missing rules in 4 of 4 soaks on the 2-vCPU EPYC (at 2.3-22.2 min, docs/reliability.md).
On the daemon's CPU the same stop stops the master too: the daemon sees a late wake-up
(overruns, missed cycles), as on a host without a real-time kernel. So the bench (tools/soak.py,
the bus and integration tests) puts both cycles on :func:`shared_cpu`: the simulator's with
``firmware-sim --cpu``, the daemon's with ``daemon.cpu``.
"""

from __future__ import annotations

import os

__all__ = ["ANY_CPU", "allowed_cpus", "cpu_refusal", "shared_cpu"]

ANY_CPU = -1  # not pinned: wherever the kernel puts the thread


def allowed_cpus() -> list[int]:
    """The CPUs this process may run on, in order."""
    return sorted(os.sched_getaffinity(0))


def cpu_refusal(cpu: int) -> str | None:
    """Why a cycle cannot be pinned to ``cpu`` here, in words; None where it can
    (:data:`ANY_CPU` always can)."""
    allowed = allowed_cpus()
    if cpu == ANY_CPU or cpu in allowed:
        return None
    return f"CPU {cpu} is not one of this process's CPUs {allowed}"


def shared_cpu() -> int:
    """The CPU both cycles share on the bench: this process's last; :data:`ANY_CPU` where it
    has one CPU only (nothing to choose, and nothing a pin would change)."""
    cpus = allowed_cpus()
    return cpus[-1] if len(cpus) > 1 else ANY_CPU

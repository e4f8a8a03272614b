"""firmware_sim.cpus: which CPU a cycle may be pinned to, and the one the bench shares."""

from __future__ import annotations

import os

import pytest

from firmware_sim import cpus


def test_any_cpu_and_every_allowed_one_are_accepted() -> None:
    assert cpus.cpu_refusal(cpus.ANY_CPU) is None
    for cpu in os.sched_getaffinity(0):
        assert cpus.cpu_refusal(cpu) is None


def test_a_cpu_this_process_may_not_use_is_refused_by_number() -> None:
    refusal = cpus.cpu_refusal(4096)
    assert refusal is not None and "CPU 4096" in refusal
    assert str(cpus.allowed_cpus()) in refusal


@pytest.mark.parametrize(("allowed", "shared"), [({0, 1}, 1), ({2, 5, 3}, 5), ({3}, cpus.ANY_CPU)])
def test_shared_cpu_is_the_last_allowed_or_none_on_one_cpu(
    monkeypatch: pytest.MonkeyPatch, allowed: set[int], shared: int
) -> None:
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: allowed)
    assert cpus.shared_cpu() == shared

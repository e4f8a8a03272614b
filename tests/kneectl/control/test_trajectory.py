"""Gait and jog trajectories: range, periodicity, smoothness, speed bound, no allocation."""

from __future__ import annotations

import math
import tracemalloc

import numpy as np
import pytest

from kneectl.config import GaitConfig, load_config
from kneectl.control import trajectory as tr
from kneectl.control.normative_gait import KNEE_FLEXION_DEG


@pytest.fixture(scope="module")
def gait_cfg() -> GaitConfig:
    return load_config().trajectory.gait


def gait(gait_cfg: GaitConfig, speed_kph: float = 1.0) -> tuple[np.ndarray, float]:
    cycle_s = tr.gait_cycle_s(gait_cfg, speed_kph)
    traj = tr.new_trajectory()
    tr.set_gait(traj, tr.gait_shape(gait_cfg), 0.0, cycle_s)
    return traj, cycle_s


def test_cycle_time_follows_walking_speed(gait_cfg: GaitConfig) -> None:
    assert tr.gait_cycle_s(gait_cfg, 1.0) == pytest.approx(2.8)  # paper 5.1
    assert tr.gait_cycle_s(gait_cfg, 5.15) == pytest.approx(1.14, abs=0.01)
    assert tr.gait_cycle_s(gait_cfg, 2.0) < tr.gait_cycle_s(gait_cfg, 1.0)
    with pytest.raises(ValueError, match="positive"):
        tr.gait_cycle_s(gait_cfg, 0.0)


@pytest.mark.parametrize("speed_kph", [1.0, 2.0])
def test_gait_spans_the_configured_range(gait_cfg: GaitConfig, speed_kph: float) -> None:
    traj, cycle_s = gait(gait_cfg, speed_kph)
    angle_deg = np.degrees(tr.sample(traj, np.linspace(0.0, cycle_s, 20001))[:, 0])
    assert angle_deg.min() == pytest.approx(gait_cfg.min_angle_deg, abs=0.01)
    assert angle_deg.max() == pytest.approx(gait_cfg.max_angle_deg, abs=0.01)


def test_gait_is_periodic_in_value_and_two_derivatives(gait_cfg: GaitConfig) -> None:
    traj, cycle_s = gait(gait_cfg)
    times = np.linspace(0.0, cycle_s, 97)
    np.testing.assert_allclose(
        tr.sample(traj, times), tr.sample(traj, times + 3 * cycle_s), atol=1e-9
    )


def test_gait_is_the_fourier_series_term_by_term(gait_cfg: GaitConfig) -> None:
    """The jitted evaluation (cos kφ, sin kφ by angle addition) against the series written
    out with numpy's own cos and sin of kφ, also after an hour of gait."""
    traj, cycle_s = gait(gait_cfg)
    shape = tr.gait_shape(gait_cfg)
    k = np.arange(1, shape.harmonics + 1)
    omega = 2.0 * math.pi / cycle_s
    for t in np.concatenate((np.linspace(0.0, cycle_s, 41), 3600.0 + np.linspace(0.0, 1.0, 7))):
        phase = omega * t
        c, s = np.cos(k * phase), np.sin(k * phase)
        x = shape.a[0] + c @ shape.a[1:] + s @ shape.b[1:]
        v = (k * omega * (s * -shape.a[1:] + c * shape.b[1:])).sum()
        a = -((k * omega) ** 2 * (c * shape.a[1:] + s * shape.b[1:])).sum()
        got = tr.sample(traj, np.array([t]))[0]
        np.testing.assert_allclose(got, [x, v, a], rtol=1e-11, atol=1e-11)


def test_gait_derivatives_match_finite_differences(gait_cfg: GaitConfig) -> None:
    """Continuous to the second derivative: the analytic ẋ and ẍ are those of x."""
    traj, cycle_s = gait(gait_cfg)
    h = 1e-5
    for t in np.linspace(0.0, cycle_s, 53):
        x_minus, x0, x_plus = tr.sample(traj, np.array([t - h, t, t + h]))
        assert x0[1] == pytest.approx((x_plus[0] - x_minus[0]) / (2 * h), abs=1e-5)
        assert x0[2] == pytest.approx((x_plus[1] - x_minus[1]) / (2 * h), abs=1e-4)


def test_gait_follows_the_normative_curve(gait_cfg: GaitConfig) -> None:
    """Mapped back onto the data's own range, the fit stays within 1.5° of every sample."""
    traj, cycle_s = gait(gait_cfg)
    data = np.asarray(KNEE_FLEXION_DEG)
    phases = np.arange(len(data)) / len(data)
    fitted = np.degrees(tr.sample(traj, phases * cycle_s)[:, 0])
    dense = np.degrees(tr.sample(traj, np.linspace(0.0, cycle_s, 4001))[:, 0])
    # invert the affine map onto [min, max] using the fit's own extremes
    lo, hi = dense.min(), dense.max()
    full = tr._series(
        *tr._fourier_fit(data, gait_cfg.harmonics), np.linspace(0.0, 2 * math.pi, 4001)
    )
    back = (fitted - lo) / (hi - lo) * (full.max() - full.min()) + full.min()
    assert np.max(np.abs(back - data)) < 1.5


def test_minimum_jerk_jog_starts_and_ends_at_rest() -> None:
    traj = tr.new_trajectory()
    start, target = math.radians(10.0), math.radians(30.0)
    duration = tr.set_jog(traj, 1.0, start, target, math.radians(30.0))
    begin, end = tr.sample(traj, np.array([1.0, 1.0 + duration]))
    np.testing.assert_allclose(begin, [start, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(end, [target, 0.0, 0.0], atol=1e-12)
    before, after = tr.sample(traj, np.array([0.0, 1.0 + 2 * duration]))
    np.testing.assert_allclose(before, [start, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(after, [target, 0.0, 0.0], atol=1e-12)


@pytest.mark.parametrize("distance_deg", [0.5, 5.0, 20.0, -45.0])
def test_jog_speed_never_exceeds_its_bound(distance_deg: float) -> None:
    traj = tr.new_trajectory()
    bound = math.radians(30.0)
    duration = tr.set_jog(traj, 0.0, 0.2, 0.2 + math.radians(distance_deg), bound)
    speeds = np.abs(tr.sample(traj, np.linspace(0.0, duration, 5001))[:, 1])
    assert speeds.max() <= bound * (1 + 1e-9)
    if abs(distance_deg) >= 5.0:  # long jogs use the speed they are allowed
        assert speeds.max() == pytest.approx(bound, rel=1e-3)


def test_quintic_from_motion_ends_at_rest_with_continuous_start() -> None:
    traj = tr.new_trajectory()
    tr.set_quintic(traj, 0.0, 0.5, 0.3, 0.4, v0_rad_s=0.8, a0_rad_s2=-2.0)
    start, end = tr.sample(traj, np.array([0.0, 0.5]))
    np.testing.assert_allclose(start, [0.3, 0.8, -2.0], atol=1e-12)
    np.testing.assert_allclose(end, [0.4, 0.0, 0.0], atol=1e-12)


def test_evaluate_does_not_allocate(gait_cfg: GaitConfig) -> None:
    traj, _ = gait(gait_cfg)
    out = np.zeros(3)
    tr.evaluate(traj, 0.1, out)  # compiled before measuring
    tracemalloc.start()
    try:
        before = tracemalloc.take_snapshot()
        for k in range(20000):
            tr.evaluate(traj, k * 1e-3, out)
        after = tracemalloc.take_snapshot()
    finally:
        tracemalloc.stop()
    grown = sum(s.size_diff for s in after.compare_to(before, "filename") if s.size_diff > 0)
    assert grown < 1024  # the snapshot machinery itself, not 20000 calls


def test_bad_arguments_are_refused() -> None:
    traj = tr.new_trajectory()
    with pytest.raises(ValueError, match="duration"):
        tr.set_quintic(traj, 0.0, 0.0, 0.0, 1.0)
    with pytest.raises(ValueError, match="speed"):
        tr.minimum_jerk_duration_s(1.0, 0.0)

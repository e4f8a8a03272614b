"""The fused kernel against the numpy reference, and the signs of the Lyapunov argument."""

from __future__ import annotations

import math

import numpy as np
import pytest

from kneectl.config import Config, load_config, replace
from kneectl.control import kernel as K
from kneectl.control import trajectory as tr
from kneectl.control.model import nominal_model
from tests.kneectl.control.reference_step import ReferenceController, reference_from_config

TOLERANCE = 1e-12


@pytest.fixture(scope="module")
def cfg() -> Config:
    return load_config()


def reference_for(cfg: Config, ctl: K.ControllerArrays) -> ReferenceController:
    """The reference in the same state as ``ctl`` (its weights and switches)."""
    return reference_from_config(cfg, rbf_on=bool(ctl.p[K.P_RBF_ON]), w=ctl.w)


def close(a: float, b: float) -> bool:
    return abs(a - b) <= TOLERANCE * max(1.0, abs(b))


OUTPUTS = {
    "z1": K.O_Z1,
    "x2bar": K.O_X2BAR,
    "x2d": K.O_X2D,
    "dx2d": K.O_DX2D,
    "z2": K.O_Z2,
    "f_hat": K.O_F_HAT,
    "u_request": K.O_U_REQUEST,
    "u": K.O_U,
    "saturated": K.O_SATURATED,
    "w_norm": K.O_W_NORM,
    "slew_limited": K.O_SLEW_LIMITED,
    "adapted": K.O_ADAPTED,
}


def gait(cfg: Config) -> np.ndarray:
    traj = tr.new_trajectory()
    tr.set_gait(traj, tr.gait_shape(cfg.trajectory.gait), 0.0, 2.8)
    return traj


@pytest.mark.parametrize("rbf_enabled", [True, False])
def test_kernel_matches_numpy_reference_over_random_states(cfg: Config, rbf_enabled: bool) -> None:
    rng = np.random.default_rng(20261213)
    traj = gait(cfg)
    desired = np.zeros(3)
    counts = dict.fromkeys(("checked", "saturated", "slew_limited", "adapted"), 0)
    for trial in range(400):
        ctl = K.ControllerArrays(cfg, rbf_enabled=rbf_enabled)
        # inside the projection's box, where the weights always are (they start at 0)
        weights = rng.normal(0.0, 5.0 if trial % 3 else 40.0, ctl.node_count)
        limit = cfg.controller.weight_limit_nm
        ctl.set_weights(np.clip(weights, -limit, limit))
        ref = reference_for(cfg, ctl)
        t = rng.uniform(0.0, 2.8)
        for _ in range(6):  # a short sequence: filter, previous torque and weights evolve
            tr.evaluate(traj, t, desired)
            if trial % 2:  # anywhere in the range of motion and beyond
                x1 = rng.uniform(math.radians(-15), math.radians(75))
                x2 = rng.uniform(-5.0, 5.0)
            else:  # near the desired state, where the controller lives
                x1 = desired[0] + rng.normal(0.0, 0.01)
                x2 = desired[1] + rng.normal(0.0, 0.05)
            u = ctl.step(traj, t, x1, x2)
            expected = ref.step(x1, x2, desired[0], desired[1], desired[2])
            assert close(u, expected["u"])
            for name, index in OUTPUTS.items():
                assert close(float(ctl.out[index]), expected[name]), (name, trial)
            np.testing.assert_allclose(ctl.w, ref.w, rtol=TOLERANCE, atol=TOLERANCE)
            counts["checked"] += 1
            for name in ("saturated", "slew_limited", "adapted"):
                counts[name] += int(expected[name])
            t += cfg.loop.period_s
    assert counts["checked"] == 2400
    # every branch was compared: saturated, slew-limited, adapting and frozen
    assert 100 < counts["saturated"] < 2300
    assert 100 < counts["slew_limited"] < 2300
    if rbf_enabled:
        assert 100 < counts["adapted"] < 2300
    else:
        assert counts["adapted"] == 0


def test_window_leaves_out_a_negligible_share_of_the_basis(cfg: Config) -> None:
    """The kernel evaluates 5 nodes per direction; the reference with no window agrees to
    the bound docs/controller.md §4 gives (e⁻⁶ of the nearest node per direction)."""
    rng = np.random.default_rng(7)
    windowed = reference_from_config(cfg)
    full = reference_from_config(cfg)
    full.window = 10**6
    worst = 0.0
    for _ in range(300):
        x1 = rng.uniform(0.0, 1.1)
        x2 = rng.uniform(-3.0, 3.0)
        inputs = np.array([x1, x2, x1, x2, x2])
        ddx1d = rng.uniform(-25.0, 25.0)
        a, b = windowed.phi(inputs, ddx1d), full.phi(inputs, ddx1d)
        worst = max(worst, float(np.abs(a - b).sum()))
    assert worst < 3 * 2 * math.exp(-6.0)  # three directions, both sides


def test_basis_is_normalised_so_equal_weights_give_that_torque(cfg: Config) -> None:
    ctl = K.ControllerArrays(cfg)
    ctl.set_weights(7.5)
    traj = gait(cfg)
    for t, x1, x2 in ((0.0, 0.1, 0.5), (1.0, 0.9, -2.0), (2.0, 3.0, 40.0), (0.5, -2.0, -40.0)):
        ctl.step(traj, t, x1, x2)
        assert ctl.out[K.O_F_HAT] == pytest.approx(7.5, rel=1e-12)


def test_far_outside_the_grid_the_edge_weights_hold_and_nothing_is_nan(cfg: Config) -> None:
    ctl = K.ControllerArrays(cfg)
    na, nv, nl = ctl.shape
    # a weight that depends on the angle and velocity node only: f̂ is then the weight of the
    # corner node the state is nearest to, whatever the acceleration factor does
    ctl.set_weights(np.repeat(np.arange(na * nv, dtype=float) / (na * nv), nl))
    ref = reference_for(cfg, ctl)
    traj = tr.new_trajectory(0.3)
    for n, (x1, x2) in enumerate(((50.0, 1e6), (-50.0, -1e6), (1e12, -1e12))):
        u = ctl.step(traj, n * 1e-3, x1, x2)  # angle and velocity off every grid
        expected = ref.step(x1, x2, 0.3, 0.0, 0.0)
        assert math.isfinite(u) and math.isfinite(ctl.out[K.O_W_NORM])
        a = na - 1 if x1 > 0 else 0
        v = nv - 1 if x2 > 0 else 0
        assert ctl.out[K.O_F_HAT] == pytest.approx(ctl.w[(a * nv + v) * nl], rel=1e-12)
        assert close(float(ctl.out[K.O_F_HAT]), expected["f_hat"])


def test_saturation_limits_torque_and_freezes_adaptation(cfg: Config) -> None:
    ctl = K.ControllerArrays(cfg)
    ctl.set_weights(40.0)
    ctl.state[K.S_U_PREV] = cfg.limits.torque_max_nm  # already at the limit: no slew
    traj = tr.new_trajectory(0.0)
    u = ctl.step(traj, 0.0, -0.3, 0.0)
    assert u == cfg.limits.torque_max_nm
    assert ctl.out[K.O_SATURATED] == 1.0
    assert ctl.out[K.O_U_REQUEST] > u
    w_before = ctl.w.copy()
    ctl.step(traj, 0.001, -0.3, 0.0)
    assert ctl.out[K.O_SATURATED] == 1.0 and ctl.out[K.O_ADAPTED] == 0.0
    np.testing.assert_array_equal(ctl.w, w_before)  # frozen while saturated (anti-windup)


def test_slew_limit_ramps_the_torque_and_freezes_adaptation(cfg: Config) -> None:
    """From a reset the torque starts at 0 and changes by at most the configured N·m per ms,
    whatever the request; the weights do not learn from a torque the plant did not get."""
    ctl = K.ControllerArrays(cfg)
    traj = tr.new_trajectory(0.0)
    per_step = cfg.controller.torque_slew_nm_per_ms * cfg.loop.period_s * 1000.0
    previous = 0.0
    for n in range(30):
        u = ctl.step(traj, n * 1e-3, -0.2, 0.0)  # far below the target: a large request
        assert abs(u - previous) <= per_step * (1.0 + 1e-12)
        previous = u
        if n == 0:
            assert u == pytest.approx(per_step)
            assert ctl.out[K.O_SLEW_LIMITED] == 1.0 and ctl.out[K.O_ADAPTED] == 0.0
            assert not ctl.w.any()
    assert previous == cfg.limits.torque_max_nm  # ramped up to the limit, then held


def test_projection_bounds_every_weight(cfg: Config) -> None:
    limit = cfg.controller.weight_limit_nm
    fast = replace(
        cfg, controller=replace(cfg.controller, adaptation_gain=1e9, torque_slew_nm_per_ms=1e9)
    )
    big = replace(fast, limits=replace(fast.limits, torque_max_nm=1e9))
    ctl = K.ControllerArrays(big)
    traj = tr.new_trajectory(0.3)
    for n in range(20):
        ctl.step(traj, n * 1e-3, 0.3, 5.0 * (-1) ** n)  # |z2| large, alternating
        assert ctl.out[K.O_ADAPTED] == 1.0
        assert np.max(np.abs(ctl.w)) <= limit
    assert np.max(np.abs(ctl.w)) == limit  # the projection acted
    assert abs(ctl.out[K.O_F_HAT]) <= limit


def test_virtual_control_is_bounded_by_the_velocity_limit(cfg: Config) -> None:
    ctl = K.ControllerArrays(cfg, rbf_enabled=False)
    traj = tr.new_trajectory(1.0)
    ctl.step(traj, 0.0, 0.0, 0.0)  # 57° behind: x̄2 = c1 · 1 rad/s ≫ the velocity limit
    v_max = math.radians(cfg.limits.velocity_max_dps)
    assert ctl.out[K.O_X2BAR] == pytest.approx(cfg.controller.c1_per_s * 1.0)
    assert ctl.out[K.O_X2D] == pytest.approx(v_max)  # started at the bounded command
    for n in range(1, 50):
        ctl.step(traj, n * 1e-3, 0.0, 0.0)
        assert ctl.out[K.O_X2D] <= v_max


def test_filter_rate_is_bounded(cfg: Config) -> None:
    ctl = K.ControllerArrays(cfg, rbf_enabled=False)
    traj = tr.new_trajectory(0.0)
    ctl.step(traj, 0.0, 0.0, 0.0)  # x2d = 0
    ctl.step(traj, 0.001, -0.05, 0.0)  # x̄2 jumps to c1 · 0.05 = 1 rad/s
    a_max = cfg.controller.virtual_acceleration_max_rad_s2
    assert ctl.out[K.O_DX2D] == a_max
    ctl.step(traj, 0.002, -0.05, 0.0)
    assert ctl.out[K.O_X2D] == pytest.approx(a_max * cfg.loop.period_s)  # moved at a_max


def test_filter_starts_at_its_input_eq23(cfg: Config) -> None:
    ctl = K.ControllerArrays(cfg)
    traj = tr.new_trajectory(0.2)
    ctl.step(traj, 0.0, 0.19, 0.0)
    assert ctl.out[K.O_X2D] == ctl.out[K.O_X2BAR]  # x2d(0) = x̄2(0)
    assert ctl.out[K.O_DX2D] == 0.0
    ctl.restart_filter()
    ctl.step(traj, 0.0, 0.195, 0.0)
    assert ctl.out[K.O_X2D] == ctl.out[K.O_X2BAR]


def test_filter_step_is_the_exact_first_order_response(cfg: Config) -> None:
    """With a constant x̄2 the filter follows 1 - exp(-t/τ2) exactly, sample by sample, and
    ẋ2d is the step it takes over the coming period."""
    ctl = K.ControllerArrays(cfg, rbf_enabled=False)
    traj = tr.new_trajectory(0.0)
    ctl.step(traj, 0.0, 0.0, 0.0)  # x2d = 0
    x1 = -0.001  # z1 = -0.001 => x̄2 = +c1 · 0.001 from now on (within the rate bound)
    target = cfg.controller.c1_per_s * 0.001
    tau2 = cfg.controller.tau2_s
    period = cfg.loop.period_s
    for n in range(1, 30):
        ctl.step(traj, n * 1e-3, x1, 0.0)
        expected = target * (1.0 - math.exp(-(n - 1) * period / tau2))
        assert ctl.out[K.O_X2D] == pytest.approx(expected, rel=1e-12, abs=1e-15)
        step = (target - expected) * (1.0 - math.exp(-period / tau2))
        assert ctl.out[K.O_DX2D] == pytest.approx(step / period, rel=1e-12, abs=1e-12)


def test_update_law_sign_reduces_the_z2_error_eq29(cfg: Config) -> None:
    """V̇ contains -z2 W̃ᵀφ; eq. 29 must move f̂ against z2 (positive z2 -> smaller u)."""
    ctl = K.ControllerArrays(cfg)
    ctl.state[K.S_U_PREV] = 0.0
    traj = tr.new_trajectory(0.3)
    x1, x2 = 0.3, 0.05  # on target in angle, moving a little too fast: z2 > 0
    ctl.step(traj, 0.0, x1, x2)
    assert ctl.out[K.O_Z2] > 0.0 and ctl.out[K.O_ADAPTED] == 1.0
    ctl.step(traj, 0.001, x1, x2)
    assert ctl.out[K.O_F_HAT] < 0.0


def test_sigma_modification_leaks_the_active_weights_toward_zero(cfg: Config) -> None:
    """With z2 = 0 only the θφŴ term of eq. 29 acts: each weight shrinks by 1/(1 + TΓθφ_i)
    per step, none changes sign, and the nodes the state does not reach keep theirs."""
    sigma_cfg = replace(cfg, controller=replace(cfg.controller, sigma_modification=5e-3))
    ctl = K.ControllerArrays(sigma_cfg)
    ctl.set_weights(np.linspace(-3.0, 3.0, ctl.node_count))
    w0 = ctl.w.copy()
    ref = reference_for(sigma_cfg, ctl)
    traj = tr.new_trajectory(0.0)
    # x1 = x1d and x2 = x2d = x̄2 = 0 so z1 = z2 = 0
    for n in range(10):
        ctl.step(traj, n * 1e-3, 0.0, 0.0)
    assert ctl.out[K.O_Z2] == 0.0
    phi = ref.phi(np.zeros(5), 0.0)
    k_leak = cfg.loop.period_s * cfg.controller.adaptation_gain * 5e-3
    np.testing.assert_allclose(ctl.w, w0 / (1.0 + k_leak * phi) ** 10, rtol=1e-12)
    assert np.all(np.abs(ctl.w) <= np.abs(w0)) and np.all(ctl.w * w0 >= 0.0)
    assert np.count_nonzero(ctl.w != w0) == np.count_nonzero(phi)  # only the window leaked


def test_exact_model_without_rbf_is_eq26(cfg: Config) -> None:
    """With M̂ = M_r and Ĝ = G_r the control law is eq. 26."""
    exact = replace(
        cfg,
        model=replace(cfg.model, nominal_inertia_fraction=1.0, nominal_gravity_fraction=1.0),
        controller=replace(cfg.controller, torque_slew_nm_per_ms=1e6),  # no slew limit here
    )
    ctl = K.ControllerArrays(exact, rbf_enabled=False)
    true, _ = nominal_model(exact.model)
    traj = tr.new_trajectory(0.5)
    ctl.step(traj, 0.0, 0.499, 0.01)
    u = ctl.step(traj, 0.001, 0.4995, 0.012)
    o = ctl.out
    assert o[K.O_SLEW_LIMITED] == 0.0 and o[K.O_SATURATED] == 0.0
    expected = (
        -exact.controller.c2_nms_per_rad * o[K.O_Z2]
        + true.inertia_kgm2 * o[K.O_DX2D]
        + true.gravity_moment_nm * math.sin(0.4995)
    )
    assert u == pytest.approx(expected, rel=1e-12)


def test_reset_clears_weights_filter_and_previous_torque(cfg: Config) -> None:
    ctl = K.ControllerArrays(cfg)
    ctl.set_weights(1.0)
    ctl.state[: K.S_W_NORM_SQ] = (0.3, 1.0, 25.0)
    ctl.reset()
    assert not ctl.w.any() and not ctl.state.any()
    ctl.set_weights(1.0)
    ctl.state[: K.S_W_NORM_SQ] = (0.3, 1.0, 25.0)
    K.reset_controller(ctl.state, ctl.w)  # the cycle's own reset
    assert not ctl.w.any() and not ctl.state.any()
    ctl.step(tr.new_trajectory(0.1), 0.0, 0.1, 0.0)
    assert ctl.out[K.O_W_NORM] == 0.0


def test_one_acceleration_centre_is_the_papers_five_inputs_alone(cfg: Config) -> None:
    """With a single acceleration node the basis no longer depends on ẍ1d."""
    rbf = replace(
        cfg.controller.rbf,
        acceleration_centres_rad_s2=replace(
            cfg.controller.rbf.acceleration_centres_rad_s2, start=0.0, stop=0.0, count=1
        ),
    )
    flat = replace(cfg, controller=replace(cfg.controller, rbf=rbf))
    rng = np.random.default_rng(5)
    ctl = K.ControllerArrays(flat)
    assert ctl.shape == (17, 11, 1)
    ctl.set_weights(rng.normal(0.0, 10.0, ctl.node_count))
    ref = reference_for(flat, ctl)
    traj = gait(flat)
    desired = np.zeros(3)
    for n in range(200):
        t = 0.013 * n
        tr.evaluate(traj, t, desired)
        x1, x2 = desired[0] + rng.normal(0.0, 0.01), desired[1] + rng.normal(0.0, 0.05)
        ctl.step(traj, t, x1, x2)
        expected = ref.step(x1, x2, desired[0], desired[1], desired[2])
        assert close(float(ctl.out[K.O_F_HAT]), expected["f_hat"])
        assert close(float(ctl.out[K.O_U]), expected["u"])
        # and the same state with any other desired acceleration gives the same basis
        inputs = np.array([x1, x2, x1, x2, x2])
        np.testing.assert_allclose(ref.phi(inputs, 0.0), ref.phi(inputs, 25.0), atol=1e-12)


def test_weight_norm_kept_with_the_weights_stays_exact(cfg: Config) -> None:
    """‖Ŵ‖ is kept incrementally; after 20 000 adapting steps it is still the norm."""
    ctl = K.ControllerArrays(cfg)
    traj = gait(cfg)
    desired = np.zeros(3)
    rng = np.random.default_rng(11)
    for n in range(20_000):
        t = n * 1e-3
        tr.evaluate(traj, t, desired)
        ctl.step(traj, t, desired[0] + rng.normal(0.0, 0.003), desired[1] + rng.normal(0.0, 0.03))
    assert ctl.out[K.O_W_NORM] > 1.0
    assert ctl.out[K.O_W_NORM] == pytest.approx(np.linalg.norm(ctl.w), rel=1e-9)


def test_a_nan_reading_reaches_the_torque_and_never_the_weights(cfg: Config) -> None:
    """A NaN input makes u NaN (the daemon's non-finite check: BRIEF §4); a NaN torque counts
    as limited, so the weights are not updated with it and stay finite."""
    ctl = K.ControllerArrays(cfg)
    traj = gait(cfg)
    desired = np.zeros(3)
    for n in range(50):
        tr.evaluate(traj, n * 1e-3, desired)
        ctl.step(traj, n * 1e-3, desired[0], desired[1] + 0.01)
    before = ctl.w.copy()
    ctl.step(traj, 0.05, math.nan, 0.0)
    assert math.isnan(ctl.out[K.O_U]) and ctl.out[K.O_ADAPTED] == 0.0
    np.testing.assert_array_equal(ctl.w, before)
    assert math.isfinite(ctl.out[K.O_W_NORM])

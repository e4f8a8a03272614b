"""The torque's high-frequency RMS: what the high-pass passes and what it stops."""

from __future__ import annotations

import math

import numpy as np
import pytest

from kneectl.control.metrics import HF_CUTOFF_HZ, high_pass, rms, torque_hf_rms_nm

PERIOD_S = 0.001
T = np.arange(20_000) * PERIOD_S  # 20 s at 1 kHz


def sine(hz: float, amplitude: float = 1.0, phase: float = 0.3) -> np.ndarray:
    result: np.ndarray = amplitude * np.sin(2.0 * math.pi * hz * T + phase)
    return result


def test_gait_frequencies_are_stopped() -> None:
    """A 50 N·m torque at the gait's frequencies (harmonics up to 4 Hz) leaves < 0.2 N·m."""
    gait = np.sum([sine(0.36 * k, 50.0 / k, 0.7 * k) for k in range(1, 12)], axis=0)
    assert torque_hf_rms_nm(gait + 17.0, PERIOD_S) < 0.2


def test_chatter_passes_whole() -> None:
    for hz in (16.0, 40.0, 200.0):
        measured = torque_hf_rms_nm(sine(hz, 3.0), PERIOD_S)
        assert measured == pytest.approx(3.0 / math.sqrt(2), rel=0.01)


def test_the_cutoff_is_minus_6_db() -> None:
    """Forward and backward: the Butterworth's -3 dB twice."""
    measured = torque_hf_rms_nm(sine(HF_CUTOFF_HZ), PERIOD_S)
    assert measured == pytest.approx(0.5 / math.sqrt(2), rel=0.02)


def test_chatter_on_a_gait_is_measured_alone() -> None:
    """An 11 Hz ripple on a gait's torque: its RMS times the Butterworth's |H|², no more."""
    gait = sine(0.36, 40.0) + sine(1.08, 10.0)
    measured = torque_hf_rms_nm(gait + sine(11.0, 2.0), PERIOD_S)
    gain = 1.0 / (1.0 + (HF_CUTOFF_HZ / 11.0) ** 8)
    assert measured == pytest.approx(gain * 2.0 / math.sqrt(2), rel=0.01)


def test_ends_with_a_slope_leave_no_transient() -> None:
    """The record's ends are padded by odd reflection: a ramp and an offset give nothing."""
    ramp = 400.0 * T - 30.0  # 400 N·m/s, as a gait's torque can swing
    assert np.max(np.abs(high_pass(ramp, PERIOD_S))) < 1e-3  # N·m, on a ramp to 8000 N·m


def test_keep_selects_the_samples() -> None:
    x = np.concatenate((sine(30.0, 10.0)[:5000], np.zeros(15_000)))
    keep = T >= 6.0
    assert torque_hf_rms_nm(x, PERIOD_S, keep=keep) < 1e-3
    assert torque_hf_rms_nm(x, PERIOD_S) > 3.0


def test_bad_input() -> None:
    with pytest.raises(ValueError, match="Nyquist"):
        high_pass(np.zeros(10), PERIOD_S, cutoff_hz=600.0)
    with pytest.raises(ValueError, match="1-D"):
        high_pass(np.zeros(1), PERIOD_S)
    assert math.isnan(rms(np.zeros(0)))

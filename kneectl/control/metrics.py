"""Figures of a recorded run: how much of the torque is above the gait's own frequencies.

The gait's desired angle is a Fourier series of 8 harmonics (trajectory.py): 2.9 Hz at
1 km/h, 3.8 Hz at the highest admissible speed; the torque that moves it has its content
there too. What lies above is the controller's: ripple, chatter, a limit cycle.
:func:`torque_hf_rms_nm` is the RMS of the torque above ``HF_CUTOFF_HZ`` = 8 Hz:

    high-pass: 4th-order Butterworth at 8 Hz (two biquads, bilinear transform with the
    cutoff pre-warped), run forward and then backward over the record (zero phase: the
    magnitude is the Butterworth's squared, -6 dB at 8 Hz, -0.03 dB at 16 Hz, and a 4 Hz
    gait harmonic is attenuated 48 dB); both ends padded with the record's odd reflection,
    as long as 0.5 s, so that neither end starts the filter with a step.

It works on any sampled torque (a `kneectl simulate` run or the daemon's telemetry), one
float64 array and its sample period.
"""

from __future__ import annotations

import math

import numpy as np

from kneectl.jit import njit

__all__ = ["HF_CUTOFF_HZ", "high_pass", "rms", "torque_hf_rms_nm"]

HF_CUTOFF_HZ = 8.0
_PAD_S = 0.5
# Q of the two second-order sections of a 4th-order Butterworth: 1/(2 cos(π/8)), 1/(2 cos(3π/8))
_SECTION_Q = (1.0 / (2.0 * math.cos(math.pi / 8.0)), 1.0 / (2.0 * math.cos(3.0 * math.pi / 8.0)))


def _sections(cutoff_hz: float, period_s: float) -> np.ndarray:
    """(2, 5) rows of b0, b1, b2, a1, a2 (a0 = 1) of the high-pass biquads."""
    if not 0.0 < cutoff_hz < 0.5 / period_s:
        raise ValueError(f"cutoff {cutoff_hz} Hz must lie between 0 and the Nyquist frequency")
    k = math.tan(math.pi * cutoff_hz * period_s)
    rows = []
    for q in _SECTION_Q:
        norm = 1.0 / (1.0 + k / q + k * k)
        rows.append(
            (norm, -2.0 * norm, norm, 2.0 * (k * k - 1.0) * norm, (1.0 - k / q + k * k) * norm)
        )
    return np.array(rows)


@njit(cache=True, nogil=True)
def _filter(sections: np.ndarray, x: np.ndarray) -> np.ndarray:  # pragma: no cover - jitted
    """Cascaded biquads (transposed direct form II), each started in its steady state for a
    constant input x[0] (for a high-pass: output 0)."""
    y = x.copy()
    for row in range(sections.shape[0]):
        b0, b1, b2, a1, a2 = sections[row]
        s1 = -b0 * y[0]
        s2 = b2 * y[0]
        for i in range(y.shape[0]):
            xi = y[i]
            yi = b0 * xi + s1
            s1 = b1 * xi - a1 * yi + s2
            s2 = b2 * xi - a2 * yi
            y[i] = yi
    return y


def high_pass(values: np.ndarray, period_s: float, cutoff_hz: float = HF_CUTOFF_HZ) -> np.ndarray:
    """The zero-phase 4th-order Butterworth high-pass of the module docstring."""
    x = np.asarray(values, dtype=np.float64)
    if x.ndim != 1 or len(x) < 2:
        raise ValueError("expected a 1-D record of at least two samples")
    pad = min(len(x) - 1, round(_PAD_S / period_s))
    padded = np.concatenate(
        (2.0 * x[0] - x[pad:0:-1], x, 2.0 * x[-1] - x[-2 : -pad - 2 : -1])
    )
    sections = _sections(cutoff_hz, period_s)
    forward = _filter(sections, padded)
    both = _filter(sections, forward[::-1].copy())[::-1]
    result: np.ndarray = both[pad : pad + len(x)]
    return result


def rms(values: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(values)))) if len(values) else float("nan")


def torque_hf_rms_nm(
    torque_nm: np.ndarray,
    period_s: float,
    *,
    keep: np.ndarray | None = None,
    cutoff_hz: float = HF_CUTOFF_HZ,
) -> float:
    """RMS of the torque above ``cutoff_hz``. The whole record is filtered; ``keep`` (a
    boolean mask, e.g. the samples after the first gait cycle) selects the samples the RMS
    is taken over, so the filter's edges never fall inside them."""
    hf = high_pass(torque_nm, period_s, cutoff_hz)
    return rms(hf if keep is None else hf[keep])

"""What the controllers learn between trials (off the real-time path).

* PID-type ILC: ``u_{k+1}(t) = Q[u_k(t) + L_P e_k(t+d) + L_I int_0^{t+d} e_k + L_D e_k'(t+d)]``
  with ``d = dt`` when the one-sample look-ahead is on (the torque held over
  ``[t_i, t_{i+1})`` first shows in the state at ``t_{i+1}``) and ``d = 0`` otherwise.
* Adaptive ILC: theta_k is produced inside the trial by eq. 5; between trials it can be
  passed through the same zero-phase Q-filter before it becomes theta_{k-1} of the next trial.

``Q`` is a zero-phase Butterworth low-pass (forward-backward, :func:`scipy.signal.filtfilt`):
it removes the high-frequency content that ILC would otherwise learn from noise and
non-repeating disturbances, without the phase lag that a causal filter would add.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np


@lru_cache(maxsize=64)
def _butter(order: int, wn: float):
    """Butterworth coefficients (a[0] = 1) and the steady-state initial conditions of lfilter."""
    from scipy.signal import butter, lfilter_zi

    b, a = butter(order, wn)
    b, a = b / a[0], a / a[0]
    return b, a, lfilter_zi(b, a)


def _filtfilt_rows(b, a, zi, x, out):
    """Forward-backward direct-form-II-transposed filter of every row of ``x`` (R, n) into
    ``out``, each pass started from ``zi`` times its first sample: scipy's ``filtfilt`` after
    padding, operation for operation (the tests check it is bit-identical), compiled."""
    from .._kernels_learning import filtfilt_rows

    return filtfilt_rows(b, a, zi, x, out)


@dataclass(frozen=True)
class ZeroPhaseLowPass:
    """Zero-phase Butterworth low-pass ``Q`` over the trial's time axis.

    cutoff_hz: -3 dB frequency of the one-way filter (Hz); None = identity.
    order: Butterworth order of the one-way filter (the zero-phase result has twice it).
    dt: sample period (s).
    edges: how the trial's ends are treated. ``"gust"`` (Gustafsson's initial conditions,
        the default: no reflection artefacts at either end), ``"odd"`` (odd reflection,
        scipy's default), or ``"periodic"`` (the trial is one period of a periodic motion:
        filter three copies end to end and keep the middle one; the ends then see the
        neighbouring period instead of an artificial edge, which matters when a filter with
        a long impulse response runs over hundreds of trials).
    """

    cutoff_hz: float | None
    order: int
    dt: float
    edges: str = "gust"


    def __call__(self, x: np.ndarray, axis: int = 0) -> np.ndarray:
        """Filter ``x`` along its time ``axis``; every other axis is filtered independently
        (a batch stacks its members on one), with the same result as one by one."""
        if self.cutoff_hz is None:
            return x
        from scipy.signal import filtfilt

        nyquist = 0.5 / self.dt
        if not 0 < self.cutoff_hz < nyquist:
            raise ValueError(
                f"controller.q_filter_cutoff: must be in (0, {nyquist:g}) Hz (below Nyquist at dt={self.dt}), "
                f"got {self.cutoff_hz}"
            )
        b, a, zi = _butter(self.order, self.cutoff_hz / nyquist)
        # filter along a contiguous last axis: the fastest layout
        xt = np.ascontiguousarray(np.moveaxis(x, axis, -1))
        if self.edges == "gust":
            y = filtfilt(b, a, xt, axis=-1, method="gust")
            return np.moveaxis(y, -1, axis)
        n = xt.shape[-1]
        rows = xt.reshape(-1, n)
        if self.edges == "periodic":
            # samples 0..N cover one period: x[N] repeats x[0]; filter three periods, keep the middle
            m = n - 1
            ext = np.concatenate([rows[:, :m]] * 3, axis=1)
            keep = slice(m, 2 * m + 1)
        else:  # "odd": scipy's default padding, 3 max(len(a), len(b)) samples reflected about each end
            edge = 3 * max(len(a), len(b))
            if n <= edge:
                raise ValueError(f"controller.q_filter_edges: \"odd\" needs more than {edge} samples, got {n}")
            ext = np.concatenate([2 * rows[:, :1] - rows[:, edge:0:-1], rows,
                                  2 * rows[:, -1:] - rows[:, -2:-(edge + 2):-1]], axis=1)
            keep = slice(edge, edge + n)
        y = _filtfilt_rows(b, a, zi, np.ascontiguousarray(ext), np.empty_like(ext))[:, keep]
        return np.moveaxis(y.reshape(xt.shape), -1, axis)


def cumulative_integral(e: np.ndarray, dt: float) -> np.ndarray:
    """Running integral of e over the trial, rectangle rule as in the controller's integrator."""
    return np.cumsum(e, axis=0) * dt


def pid_ilc_update(u, e, ed, dt, l_p, l_i, l_d, lookahead: bool, q_filter: ZeroPhaseLowPass | None):
    """PID-type ILC update: the feedforward ``u_{k+1}`` (N+1, 2) from trial k's measured errors.

    ``q_filter=None`` returns the update before the Q-filter (a batch filters its members together).
    """
    de = np.asarray(l_p) * e + np.asarray(l_i) * cumulative_integral(e, dt) + np.asarray(l_d) * ed
    if lookahead:
        de = np.concatenate([de[1:], de[-1:]], axis=0)
    return u + de if q_filter is None else q_filter(u + de)

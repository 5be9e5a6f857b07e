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

        self._check()
        b, a, zi = _butter(self.order, self.cutoff_hz / (0.5 / self.dt))
        if self.edges == "gust":
            y = filtfilt(b, a, np.moveaxis(x, axis, -1), axis=-1, method="gust")
            return np.moveaxis(y, -1, axis)
        from .learning_kernels import QF_CODES, zero_phase_columns

        n = x.shape[axis]
        if self.edges == "odd" and n <= 3 * max(len(a), len(b)):
            raise ValueError(f"controller.q_filter_edges: \"odd\" needs more than {3 * max(len(a), len(b))} "
                             f"samples, got {n}")
        # time first, every other axis a column: the compiled filter runs the columns side by side
        xt = np.moveaxis(np.asarray(x, float), axis, 0)
        cols = np.ascontiguousarray(xt.reshape(n, -1))
        y = zero_phase_columns(QF_CODES[self.edges], b, a, zi, cols, np.empty_like(cols))
        return np.moveaxis(y.reshape(xt.shape), 0, axis)

    def coefficients(self):
        """``(edges code, b, a, zi)`` for the compiled between-trial step
        (:func:`rehab_ilc.control.learning_kernels.learning_step`); edges QF_NONE without a filter."""
        from .learning_kernels import QF_CODES, QF_NONE

        if self.cutoff_hz is None:
            z = np.zeros(1)
            return QF_NONE, z, z, z
        if self.edges == "gust":
            raise ValueError("the gust Q-filter is not compiled")
        self._check()
        b, a, zi = _butter(self.order, self.cutoff_hz / (0.5 / self.dt))
        return QF_CODES[self.edges], b, a, zi

    def _check(self):
        nyquist = 0.5 / self.dt
        if not 0 < self.cutoff_hz < nyquist:
            raise ValueError(
                f"controller.q_filter_cutoff: must be in (0, {nyquist:g}) Hz (below Nyquist at dt={self.dt}), "
                f"got {self.cutoff_hz}"
            )


def cumulative_integral(e: np.ndarray, dt: float) -> np.ndarray:
    """Running integral of e over the trial, rectangle rule as in the controller's integrator."""
    return np.cumsum(e, axis=0) * dt


def pid_ilc_update(u, e, ed, dt, l_p, l_i, l_d, lookahead: bool, q_filter: ZeroPhaseLowPass | None):
    """PID-type ILC update: the feedforward ``u_{k+1}`` (N+1, 2) from trial k's measured errors.

    ``q_filter=None`` returns the update before the Q-filter (a batch filters its members together).
    """
    from .learning_kernels import pid_ilc_update_into

    f = lambda v: np.ascontiguousarray(v, dtype=float)
    new = pid_ilc_update_into(f(u), f(e), f(ed), float(dt), f(l_p), f(l_i), f(l_d), bool(lookahead),
                              np.empty(np.shape(e)))
    return new if q_filter is None else q_filter(new)

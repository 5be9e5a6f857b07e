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

import math
from dataclasses import dataclass
from functools import lru_cache
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from numpy.typing import ArrayLike

    from .learning_kernels import QFilter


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

    Attributes
    ----------
    cutoff_hz : float or None
        -3 dB frequency of the one-way filter (Hz); None = identity.
    order : int
        Butterworth order of the one-way filter (the zero-phase result has twice it).
    dt : float
        Sample period (s).
    edges : {"gust", "odd", "periodic"}
        How the trial's ends are treated. ``"gust"`` (Gustafsson's initial conditions,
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
        (a batch stacks its members on one), with the same result as one by one. The compiled
        filter of the between-trial step (:meth:`compiled`)."""
        if self.cutoff_hz is None:
            return x
        from .learning_kernels import zero_phase_columns

        n = x.shape[axis]
        qf = self.compiled(n)
        if qf is None:
            return x
        # time first, every other axis a column: the compiled filter runs the columns side by side
        xt = np.moveaxis(np.asarray(x, float), axis, 0)
        cols = np.ascontiguousarray(xt.reshape(n, -1))
        y = zero_phase_columns(qf, cols, np.empty_like(cols))
        return np.moveaxis(y.reshape(xt.shape), 0, axis)

    def compiled(self, n: int) -> QFilter | None:
        """The filter for trials of ``n`` samples as the compiled between-trial step runs it.

        Parameters
        ----------
        n : int
            The trial's number of samples, N+1.

        Returns
        -------
        QFilter or None
            A :data:`rehab_ilc.control.learning_kernels.QFilter`, None without a cutoff.

        Raises
        ------
        ValueError
            Naming ``controller.q_filter_cutoff`` or ``q_filter_edges``, when the filter cannot
            run on such a trial (a cutoff not below Nyquist, a trial too short for ``"odd"``).
        """
        return _compiled(self.cutoff_hz, self.order, self.dt, self.edges, int(n))

    def _check(self):
        nyquist = 0.5 / self.dt
        if not 0 < self.cutoff_hz < nyquist:
            raise ValueError(
                f"controller.q_filter_cutoff: must be in (0, {nyquist:g}) Hz (below Nyquist at dt={self.dt}), "
                f"got {self.cutoff_hz}"
            )


@lru_cache(maxsize=64)
def _compiled(cutoff_hz, order, dt, edges, n):
    from .learning_kernels import QF_CODES, QFilter

    if cutoff_hz is None:
        return None
    empty = np.zeros((0, 0))
    ZeroPhaseLowPass(cutoff_hz, order, dt, edges)._check()
    b, a, zi = _butter(order, cutoff_hz / (0.5 / dt))
    if edges == "odd" and n <= 3 * max(len(a), len(b)):
        raise ValueError(f'controller.q_filter_edges: "odd" needs more than {3 * max(len(a), len(b))} samples, got {n}')
    p, w = gust_matrices(b, a, n) if edges == "gust" else (empty, empty)
    return QFilter(QF_CODES[edges], b, a, zi, periodic_run_in(a, n - 1), p, w)


# the periodic Q-filter's run-in: how far the filter's start must lie before the samples kept,
# so that what it remembers of that start has decayed below this fraction (far below a double's
# resolution, with room for the oscillation of complex poles)
PERIODIC_FORGET = 1e-20


def periodic_run_in(a: np.ndarray, m: int) -> int:
    """Samples of run-in before (and after) the period for the periodic Q-filter with
    denominator ``a``: until the slowest pole's response (radius r) has fallen below
    :data:`PERIODIC_FORGET`, ``log(PERIODIC_FORGET) / log(r)``, at most one period ``m``.

    Parameters
    ----------
    a : numpy.ndarray
        The filter's denominator coefficients.
    m : int
        The period, in samples.

    Returns
    -------
    int
        The run-in, in samples, between 1 and ``m`` (``m`` for a pole on or outside the unit
        circle, 1 for a filter without poles).
    """
    if len(a) < 2:
        return 1
    r = float(np.max(np.abs(np.roots(np.asarray(a, float)))))
    if r >= 1.0:
        return m
    if r < 1e-300:
        return 1
    return max(1, min(m, math.ceil(math.log(PERIODIC_FORGET) / math.log(r))))


def gust_matrices(b: np.ndarray, a: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Gustafsson's method for ``n`` samples as two matrices (the construction of scipy's
    ``_filtfilt_gust`` with the whole impulse response): ``P`` (2 order, n), the least-squares
    solution map ``pinv(M)`` from the disagreement of the backward-forward and forward-backward
    passes to the optimal initial conditions, and ``W`` (n, 2 order), what those conditions
    add to the forward-backward pass. Both depend on the filter and ``n`` only, so they are
    made once and the compiled step only multiplies.

    Parameters
    ----------
    b : numpy.ndarray
        The filter's numerator coefficients.
    a : numpy.ndarray
        The filter's denominator coefficients.
    n : int
        The number of samples the filter runs over.

    Returns
    -------
    P : numpy.ndarray
        (2 order, n), the map from the passes' disagreement to the initial conditions.
    W : numpy.ndarray
        (n, 2 order), what those initial conditions add to the forward-backward pass.
    """
    from scipy.signal import lfilter

    order = max(len(b), len(a)) - 1
    obs = np.zeros((n, order))
    zi = np.zeros(order)
    zi[0] = 1.0
    obs[:, 0] = lfilter(b, a, np.zeros(n), zi=zi)[0]
    for k in range(1, order):
        obs[k:, k] = obs[:-k, 0]
    obs_r = obs[::-1]
    s = lfilter(b, a, obs[::-1], axis=0)
    s_r = s[::-1]
    m = np.hstack((s_r - obs, obs_r - s))
    return np.ascontiguousarray(np.linalg.pinv(m)), np.ascontiguousarray(np.hstack((s_r, obs_r)))


def cumulative_integral(e: np.ndarray, dt: float) -> np.ndarray:
    """Running integral of e over the trial, rectangle rule as in the controller's integrator.

    Parameters
    ----------
    e : numpy.ndarray
        The signal, time along its first axis, e.g. (N+1, 2) errors (rad).
    dt : float
        The sample period (s).

    Returns
    -------
    numpy.ndarray
        ``int_0^{t_i} e``, the shape of ``e`` (rad s for an error in rad).
    """
    return np.cumsum(e, axis=0) * dt


def pid_ilc_update(
    u: ArrayLike,
    e: ArrayLike,
    ed: ArrayLike,
    dt: float,
    l_p: ArrayLike,
    l_i: ArrayLike,
    l_d: ArrayLike,
    lookahead: bool,
    q_filter: ZeroPhaseLowPass | None,
) -> np.ndarray:
    """PID-type ILC update: the feedforward ``u_{k+1}`` (N+1, 2) from trial k's measured errors.

    Parameters
    ----------
    u : array_like
        Trial k's feedforward, (N+1, 2) (N m).
    e : array_like
        Trial k's measured angle errors, (N+1, 2) (rad).
    ed : array_like
        Trial k's measured velocity errors, (N+1, 2) (rad/s).
    dt : float
        The sample period (s).
    l_p : array_like
        (2,) the learning gain L_P, one per joint.
    l_i : array_like
        (2,) the learning gain L_I, one per joint.
    l_d : array_like
        (2,) the learning gain L_D, one per joint.
    lookahead : bool
        Learn from the errors one sample later, ``e(t + dt)`` (the last sample repeats).
    q_filter : ZeroPhaseLowPass or None
        The Q-filter; None returns the update before the Q-filter (a batch filters its members
        together).

    Returns
    -------
    numpy.ndarray
        (N+1, 2) ``u_{k+1}`` (N m).
    """
    from .learning_kernels import pid_ilc_update_into

    f = lambda v: np.ascontiguousarray(v, dtype=float)
    new = pid_ilc_update_into(
        f(u), f(e), f(ed), float(dt), f(l_p), f(l_i), f(l_d), bool(lookahead), np.empty(np.shape(e))
    )
    return new if q_filter is None else q_filter(new)

"""Compiled core of what is learned between trials (:mod:`rehab_ilc.control.learning`): the
zero-phase Q-filter, the PID-type ILC update and the between-trial update. Kept apart so
that importing the learning module does not load numba. :func:`learning_update`, then
:func:`q_filter_into`, is the learning half of the compiled session step
(:func:`rehab_ilc.simulation.kernel.trial_end`) that ``simulate``, batches and the real-time
loop all run.
"""

from __future__ import annotations

from collections import namedtuple

import numpy as np

from ..numerics.buffers import copy_2d, copy_rows
from ..numerics.jit import kernel, leaf
from .laws import theta_update_between_trials

# what the Q-filter does at the trial's ends (control.learning.ZeroPhaseLowPass.edges);
# QF_NONE: a filter that passes everything (what a batch gives a member without a filter when
# others have one: one type for all); a session without a filter has None instead, and then
# never compiles the filter
QF_NONE, QF_PERIODIC, QF_ODD, QF_GUST = 0, 1, 2, 3
QF_CODES = {"periodic": QF_PERIODIC, "odd": QF_ODD, "gust": QF_GUST}
# The Q-filter as the compiled step runs it, for one trial length (the model:
# ZeroPhaseLowPass.compiled makes it): Butterworth (b, a) with a[0] = 1 and lfilter's
# steady-state initial conditions zi; the periodic edges' run-in (samples); for Gustafsson's
# edges the least-squares map from the naive passes' disagreement to the optimal initial
# conditions (gust_p, (2 order, N+1)) and from those to the output (gust_w, (N+1, 2 order))
QFilter = namedtuple("QFilter", ["edges", "b", "a", "zi", "run_in", "gust_p", "gust_w"])
# what is learned: nothing, the PID-ILC feedforward u_ff, or theta (AILC, combined)
LEARN_NONE, LEARN_PID_ILC, LEARN_THETA = 0, 1, 2


@kernel
def lfilter_columns(b, a, zi, x, out, reverse):
    """One pass of (b, a), a[0] = 1, over every column of ``x`` (n, C) into ``out`` (which may
    be ``x``), forward in time or (``reverse``) backward, started from ``zi`` times the pass's
    first sample; scipy's ``lfilter`` (direct form II transposed), the same order of operations.
    The columns advance together, sample by sample, so the independent recurrences overlap
    instead of waiting on one another.

    Parameters
    ----------
    b : numpy.ndarray
        The filter's numerator coefficients.
    a : numpy.ndarray
        The filter's denominator coefficients, ``a[0] = 1``, as long as ``b``.
    zi : numpy.ndarray
        (order,) lfilter's steady-state initial conditions: each column's pass starts from ``zi``
        times its first sample.
    x : numpy.ndarray
        (n, C) the signal, time along the rows.
    out : numpy.ndarray
        (n, C), receives the filtered signal; may be ``x`` itself.
    reverse : bool
        Run backward in time (from the last sample) instead of forward.

    Returns
    -------
    numpy.ndarray
        ``out``.
    """
    nz = b.shape[0] - 1
    n, ncol = x.shape
    if nz == 2:  # second order, the common case: five columns at a time in registers
        # (each recurrence alone waits on its own multiply and add every sample, so five side
        # by side cost about one and a half times what one alone does: theta with the paper's
        # regressor has five columns, the PID-ILC feedforward two); a single column left over
        # runs alone
        for c0 in range(0, ncol, 5):
            if c0 == ncol - 1:
                _lfilter2_1(b, a, zi, x, out, c0, reverse)
            else:
                _lfilter2_5(b, a, zi, x, out, c0, reverse)
        return out
    z = np.empty((nz, ncol))
    first = n - 1 if reverse else 0
    for c in range(ncol):
        for j in range(nz):
            z[j, c] = zi[j] * x[first, c]
    for k in range(n):
        i = n - 1 - k if reverse else k
        for c in range(ncol):
            xn = x[i, c]
            yn = z[0, c] + b[0] * xn
            for j in range(nz - 1):
                z[j, c] = z[j + 1, c] + xn * b[j + 1] - yn * a[j + 1]
            z[nz - 1, c] = xn * b[nz] - yn * a[nz]
            out[i, c] = yn
    return out


@leaf
def _lfilter2_5(b, a, zi, x, out, c0, reverse):
    """:func:`lfilter_columns` for a second-order filter on columns ``c0 .. c0 + 4`` of ``x``,
    each recurrence in registers and the five side by side; past the last column the last is
    filtered again (the same values written twice: the five loads of a sample come before its
    five stores, so also in place). The same operations as the general loop."""
    ncol = x.shape[1]
    n = x.shape[0]
    ca, cb, cc = c0, min(c0 + 1, ncol - 1), min(c0 + 2, ncol - 1)
    cd, ce = min(c0 + 3, ncol - 1), min(c0 + 4, ncol - 1)
    b0, b1, b2, a1, a2 = b[0], b[1], b[2], a[1], a[2]
    first = n - 1 if reverse else 0
    za0, za1 = zi[0] * x[first, ca], zi[1] * x[first, ca]
    zb0, zb1 = zi[0] * x[first, cb], zi[1] * x[first, cb]
    zc0, zc1 = zi[0] * x[first, cc], zi[1] * x[first, cc]
    zd0, zd1 = zi[0] * x[first, cd], zi[1] * x[first, cd]
    ze0, ze1 = zi[0] * x[first, ce], zi[1] * x[first, ce]
    for k in range(n):
        i = n - 1 - k if reverse else k
        xa, xb, xc, xd, xe = x[i, ca], x[i, cb], x[i, cc], x[i, cd], x[i, ce]
        ya = za0 + b0 * xa
        yb = zb0 + b0 * xb
        yc = zc0 + b0 * xc
        yd = zd0 + b0 * xd
        ye = ze0 + b0 * xe
        za0 = za1 + xa * b1 - ya * a1
        zb0 = zb1 + xb * b1 - yb * a1
        zc0 = zc1 + xc * b1 - yc * a1
        zd0 = zd1 + xd * b1 - yd * a1
        ze0 = ze1 + xe * b1 - ye * a1
        za1 = xa * b2 - ya * a2
        zb1 = xb * b2 - yb * a2
        zc1 = xc * b2 - yc * a2
        zd1 = xd * b2 - yd * a2
        ze1 = xe * b2 - ye * a2
        out[i, ca] = ya
        out[i, cb] = yb
        out[i, cc] = yc
        out[i, cd] = yd
        out[i, ce] = ye


@leaf
def _lfilter2_1(b, a, zi, x, out, c, reverse):
    """:func:`_lfilter2_5` for the one column ``c``: the same operations, in the same order."""
    n = x.shape[0]
    b0, b1, b2, a1, a2 = b[0], b[1], b[2], a[1], a[2]
    first = n - 1 if reverse else 0
    z0, z1 = zi[0] * x[first, c], zi[1] * x[first, c]
    for k in range(n):
        i = n - 1 - k if reverse else k
        xn = x[i, c]
        yn = z0 + b0 * xn
        z0 = z1 + xn * b1 - yn * a1
        z1 = xn * b2 - yn * a2
        out[i, c] = yn


# the periodic Q-filter's run-in: how far the filter's start must lie before the samples kept,
# so that what it remembers of that start has decayed below this fraction (far below a double's
# resolution, with room for the oscillation of complex poles)
PERIODIC_FORGET = 1e-20


@kernel
def zero_phase_columns(qf, x, out):
    """The Q-filter ``qf`` (a :data:`QFilter`) of :class:`~rehab_ilc.control.learning.ZeroPhaseLowPass`
    on each column of ``x`` (n, C), into ``out``. ``qf.edges``: QF_PERIODIC (samples 0..n-1
    are one period, x[n-1] repeating x[0]: the periodic steady state of both passes, as three
    periods end to end with the middle one kept, to within rounding), QF_ODD (scipy's default:
    ``3 max(len(a), len(b))`` samples reflected about each end) or QF_GUST (Gustafsson's
    initial conditions, as ``scipy.signal.filtfilt(method="gust")``).

    Parameters
    ----------
    qf : QFilter
        The Q-filter for trials of ``n`` samples (:meth:`~rehab_ilc.control.learning.ZeroPhaseLowPass.compiled`).
    x : numpy.ndarray
        (n, C) the signal, time along the rows.
    out : numpy.ndarray
        (n, C), receives the filtered signal.

    Returns
    -------
    numpy.ndarray
        ``out``.
    """
    b, a, zi = qf.b, qf.a, qf.zi
    n, ncol = x.shape
    if qf.edges == QF_GUST:
        _gust_columns(qf, x, out)
        return out
    if qf.edges == QF_PERIODIC:
        m = n - 1
        run = qf.run_in
        if run < m:
            # each pass runs in over ``run`` samples of the periodic signal before the period
            # (the filter has by then forgotten where it started: QFilter.run_in), so what each
            # pass keeps is its periodic steady state: forward over [-run, m), then backward over
            # the forward output's [0, m + run), read periodically
            # (each periodic read as two block copies)
            ext = np.empty((m + run, ncol))
            copy_rows(x, m - run, run, ext, 0)
            copy_rows(x, 0, m, ext, run)
            lfilter_columns(b, a, zi, ext, ext, False)
            # the forward output's period moved to the front (each row read before it is
            # written), then its first ``run`` samples again after it
            copy_rows(ext, run, m, ext, 0)
            copy_rows(ext, 0, run, ext, m)
            lfilter_columns(b, a, zi, ext, ext, True)
            copy_rows(ext, 0, m, out, 0)
            for c in range(ncol):
                out[m, c] = out[0, c]  # x[n-1] repeats x[0]
            return out
        # a filter that remembers longer than a period: three periods end to end, the middle kept
        ext = np.empty((3 * m, ncol))
        for r in range(3 * m):
            for c in range(ncol):
                ext[r, c] = x[r % m, c]
        first = m
    else:
        edge = 3 * max(a.shape[0], b.shape[0])
        ext = np.empty((n + 2 * edge, ncol))
        for i in range(edge):
            for c in range(ncol):
                ext[i, c] = 2 * x[0, c] - x[edge - i, c]
                ext[edge + n + i, c] = 2 * x[n - 1, c] - x[n - 2 - i, c]
        for i in range(n):
            for c in range(ncol):
                ext[edge + i, c] = x[i, c]
        first = edge
    lfilter_columns(b, a, zi, ext, ext, False)
    lfilter_columns(b, a, zi, ext, ext, True)  # in place: each sample is read before it is written
    for i in range(n):
        for c in range(ncol):
            out[i, c] = ext[first + i, c]
    return out


@kernel
def _gust_columns(qf, x, out):
    """Gustafsson's forward-backward filter (F. Gustafsson, IEEE Trans. Signal Processing 44(4),
    1996), as scipy's ``_filtfilt_gust`` computes it: the forward-backward and backward-forward
    passes from zero initial conditions, the initial conditions that make them agree in the
    least-squares sense (``qf.gust_p`` times their difference), and the forward-backward pass
    corrected by what those initial conditions add (``qf.gust_w`` times them)."""
    n, ncol = x.shape
    zero = np.zeros(qf.zi.shape[0])
    fb = np.empty((n, ncol))
    bf = np.empty((n, ncol))
    lfilter_columns(qf.b, qf.a, zero, x, fb, False)
    lfilter_columns(qf.b, qf.a, zero, fb, fb, True)
    lfilter_columns(qf.b, qf.a, zero, x, bf, True)
    lfilter_columns(qf.b, qf.a, zero, bf, bf, False)
    p, w = qf.gust_p, qf.gust_w
    n_ic = p.shape[0]
    ic = np.empty(n_ic)
    for c in range(ncol):
        for r in range(n_ic):
            s = 0.0
            for i in range(n):
                s += p[r, i] * (bf[i, c] - fb[i, c])
            ic[r] = s
        for i in range(n):
            s = fb[i, c]
            for r in range(n_ic):
                s += w[i, r] * ic[r]
            out[i, c] = s


@kernel
def pid_ilc_update_into(u, e, ed, dt, l_p, l_i, l_d, lookahead, out):
    """``out = u + L_P e(t+d) + L_I int_0^{t+d} e + L_D e'(t+d)`` (N+1, 2), before the Q-filter;
    the integral is the running rectangle sum (``cumsum(e) dt``), ``d`` one sample with the
    look-ahead (the last sample then repeats).

    Parameters
    ----------
    u : numpy.ndarray
        (N+1, 2) trial k's feedforward u_k (N m).
    e : numpy.ndarray
        (N+1, 2) trial k's angle errors (rad).
    ed : numpy.ndarray
        (N+1, 2) trial k's velocity errors (rad/s).
    dt : float
        The sample period (s).
    l_p : numpy.ndarray
        (2,) L_P, per joint.
    l_i : numpy.ndarray
        (2,) L_I, per joint.
    l_d : numpy.ndarray
        (2,) L_D, per joint.
    lookahead : bool
        ``d = dt`` (True) or ``d = 0``.
    out : numpy.ndarray
        (N+1, 2), receives u_{k+1} before the Q-filter (N m); not ``u``, which is read after
        ``out`` is written.

    Returns
    -------
    numpy.ndarray
        ``out``.
    """
    n = e.shape[0]
    for j in range(2):
        s = 0.0
        for i in range(n):
            s += e[i, j]
            out[i, j] = l_p[j] * e[i, j] + l_i[j] * (s * dt) + l_d[j] * ed[i, j]
    if lookahead:
        for i in range(n - 1):
            for j in range(2):
                out[i, j] = out[i + 1, j]
    for i in range(n):
        for j in range(2):
            out[i, j] = u[i, j] + out[i, j]
    return out


# What a session's between-trial step is made of, by name: the constants of its learning law
# and Q-filter (the model: Member.learning_constants), and the signals a trial logged that it
# learns from (the data)
Learning = namedtuple(
    "Learning",
    [
        "learn",  # LEARN_NONE, LEARN_PID_ILC or LEARN_THETA
        "l_p",
        "l_i",
        "l_d",  # (2,) PID-ILC learning gains
        "lookahead",  # bool: PID-ILC learns e(t + dt) (the paper's look-ahead)
        "shift",  # int: samples of look-ahead of the between-trial theta update
        "q_filter",  # a QFilter, or None: no Q-filter
    ],
)
TrialSignals = namedtuple("TrialSignals", ["theta", "q_meas", "qd_meas", "e_meas", "ed_meas"])
NO_MASK = np.ones(0, dtype=np.bool_)  # learning_update's mask that learns at every sample


@kernel
def learning_update(lc, ctrl, dt, u_ff, theta_prev, log, mask):
    """What trial k teaches trial k+1 before the Q-filter, from its logs (measured signals
    only): the raw next ``u_ff`` (PID-ILC, LEARN_PID_ILC) or theta (LEARN_THETA: the in-trial
    theta of eq. 5, then a view of ``log.theta`` to be read only, or the between-trial update
    with look-ahead when ``ctrl.update_in_trial`` is off), (N+1, .).

    Parameters
    ----------
    lc : Learning
        A :data:`Learning`: what is learned (``lc.learn``), the PID-ILC gains and look-ahead,
        the between-trial update's shift.
    ctrl : ControllerParams
        The law's parameters (:data:`~rehab_ilc.control.laws.ControllerParams`), for theta.
    dt : float
        The sample period (s).
    u_ff : numpy.ndarray
        (N+1, 2) the feedforward the trial ran on (N m).
    theta_prev : numpy.ndarray
        (N+1, m) the theta_{k-1} the trial ran on.
    log : TrialSignals
        A :data:`TrialSignals` of the trial: its theta, measured angles and velocities and the
        errors the law saw.
    mask : numpy.ndarray
        (N+1,) bool, or :data:`NO_MASK`: learn at the samples where it is True only,
        elsewhere the next trial keeps what this one ran on.

    Returns
    -------
    numpy.ndarray
        (N+1, 2) the raw next ``u_ff`` (N m) or (N+1, m) the raw next theta; (0, 0) with
        LEARN_NONE.
    """
    if lc.learn == LEARN_PID_ILC:
        raw = np.empty_like(u_ff)
        pid_ilc_update_into(u_ff, log.e_meas, log.ed_meas, dt, lc.l_p, lc.l_i, lc.l_d, lc.lookahead, raw)
        before = u_ff
    elif lc.learn == LEARN_THETA:
        if ctrl.update_in_trial:
            raw = log.theta.copy() if mask.shape[0] > 0 else log.theta
        else:
            raw = np.empty_like(log.theta)
            if ctrl.regressor_on_reference:  # reference = measured + the error the law saw
                theta_update_between_trials(
                    ctrl, log.q_meas + log.e_meas, log.qd_meas + log.ed_meas, log.ed_meas, log.theta, lc.shift, raw
                )
            else:
                theta_update_between_trials(ctrl, log.q_meas, log.qd_meas, log.ed_meas, log.theta, lc.shift, raw)
        before = theta_prev
    else:
        return np.empty((0, 0))
    if mask.shape[0] > 0:  # where the trial did not run as the others, nothing is learned
        for i in range(raw.shape[0]):
            if not mask[i]:
                for c in range(raw.shape[1]):
                    raw[i, c] = before[i, c]
    return raw


@kernel
def q_filter_into(qf, x, out):
    """``out`` = the Q-filter ``qf`` of ``x``; ``qf`` None (or edges QF_NONE): ``x`` itself.
    With ``qf`` None numba prunes the filter's branch at compile time, so a session without a
    Q-filter never compiles it (seconds of a cold start); not inlined, which would lose that.

    Parameters
    ----------
    qf : QFilter or None
        The Q-filter (a :data:`QFilter`), or None for none.
    x : numpy.ndarray
        (N+1, C) the signal, time along the rows.
    out : numpy.ndarray
        (N+1, C), receives the filtered signal (a copy of ``x`` without a filter).
    """
    if qf is None:
        copy_2d(x, out)
    elif qf.edges == QF_NONE:
        copy_2d(x, out)
    else:
        zero_phase_columns(qf, x, out)

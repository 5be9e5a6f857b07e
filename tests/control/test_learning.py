"""Between-trial learning: the Q-filter is zero-phase, unit gain at DC, and kills high frequencies."""

import numpy as np
import pytest

from rehab_ilc.control.learning import ZeroPhaseLowPass, pid_ilc_update


@pytest.mark.parametrize("edges", ["gust", "odd", "periodic"])
def test_q_filter_zero_phase_and_attenuation(edges):
    dt = 1e-3
    t = np.arange(1001) * dt
    slow = np.sin(2 * np.pi * 2 * t)
    fast = 0.5 * np.sin(2 * np.pi * 200 * t)
    q = ZeroPhaseLowPass(20.0, 2, dt, edges)
    y = q(np.stack([slow + fast, slow], axis=1))
    inner = slice(100, 900)
    # the slow component passes without delay (zero phase) and the fast one is removed
    np.testing.assert_allclose(y[inner, 1], slow[inner], atol=2e-3)
    assert np.abs(y[inner, 0] - slow[inner]).max() < 5e-3


def test_periodic_edges_keep_a_periodic_signal_periodic():
    dt = 1e-3
    t = np.arange(1001) * dt
    x = np.cos(2 * np.pi * t)[:, None]
    y = ZeroPhaseLowPass(5.0, 2, dt, "periodic")(x)
    np.testing.assert_allclose(y, x, atol=2e-3)
    assert abs(y[0, 0] - y[-1, 0]) < 1e-9


def test_q_filter_identity_when_off():
    x = np.random.default_rng(0).standard_normal((50, 2))
    assert ZeroPhaseLowPass(None, 2, 1e-3)(x) is x


def test_q_filter_refuses_cutoff_above_nyquist():
    with pytest.raises(ValueError, match="q_filter_cutoff"):
        ZeroPhaseLowPass(600.0, 2, 1e-3)(np.zeros((10, 2)))


def test_lookahead_shifts_by_one_sample():
    e = np.arange(10.0)[:, None] * np.ones((1, 2))
    u = pid_ilc_update(np.zeros((10, 2)), e, 0 * e, 1.0, [1, 1], [0, 0], [0, 0], True, ZeroPhaseLowPass(None, 2, 1.0))
    np.testing.assert_array_equal(u[:-1, 0], e[1:, 0])
    u0 = pid_ilc_update(np.zeros((10, 2)), e, 0 * e, 1.0, [1, 1], [0, 0], [0, 0], False, ZeroPhaseLowPass(None, 2, 1.0))
    np.testing.assert_array_equal(u0, e)


@pytest.mark.parametrize("order, columns", [(1, 3), (2, 1), (2, 3), (2, 5), (2, 6), (2, 9), (4, 3)])
@pytest.mark.parametrize("edges", ["odd", "periodic"])
def test_compiled_q_filter_is_scipys_filtfilt_bit_for_bit(order, columns, edges):
    """Every grouping of the columns (second order: five side by side, past the last column
    the last again, and a single one left over) does scipy's operations in scipy's order."""
    from scipy.signal import butter, filtfilt

    dt, cutoff = 1e-3, 12.0
    x = np.random.default_rng(order).standard_normal((1001, columns))
    b, a = butter(order, cutoff / (0.5 / dt))
    if edges == "odd":
        want = filtfilt(b, a, x, axis=0)
    else:
        n = x.shape[0] - 1
        want = filtfilt(b, a, np.concatenate([x[:n]] * 3), axis=0, padtype=None)[n:2 * n + 1]
    got = ZeroPhaseLowPass(cutoff, order, dt, edges)(x)
    if edges == "odd":
        np.testing.assert_array_equal(got, want)
    else:
        # a shorter run-in than a whole period: the same to within rounding. Both are that far
        # from the periodic steady state itself (five periods in long double: each within
        # 0.6-1.2e-14 of its largest value on these inputs, a filter with poles this slow
        # carrying each rounding over hundreds of samples), so they may differ by both
        np.testing.assert_allclose(got, want, rtol=0, atol=3e-14 * np.abs(want).max())
    # and stacked members along another axis give the same rows
    stacked = ZeroPhaseLowPass(cutoff, order, dt, edges)(np.stack([x, 2 * x]), axis=1)
    np.testing.assert_array_equal(stacked[0], got)


@pytest.mark.parametrize("cutoff", [2.0, 5.0, 15.0, 60.0])
def test_periodic_q_filter_run_in_forgets_its_start(cutoff):
    """The periodic filter starts ``periodic_run_in`` samples before the period: by then the
    filter's response to its start (its impulse response) has decayed below PERIODIC_FORGET
    of its peak; a filter too slow for that within a period runs in over a whole period, which
    is three periods end to end, bit for bit."""
    from scipy.signal import butter, filtfilt, lfilter

    from rehab_ilc._kernels_learning import PERIODIC_FORGET, periodic_run_in

    dt, n = 1e-3, 1001
    b, a = butter(2, cutoff / (0.5 / dt))
    run = periodic_run_in(a / a[0], n - 1)
    h = lfilter(b, a, np.r_[1.0, np.zeros(4 * n)])
    if run < n - 1:
        assert np.abs(h[run:]).max() < 10 * PERIODIC_FORGET * np.abs(h).max()
        assert np.abs(h[run // 2:]).max() > PERIODIC_FORGET * np.abs(h).max()  # and not far longer than needed
    else:
        x = np.random.default_rng(1).standard_normal((n, 2))
        want = filtfilt(b, a, np.concatenate([x[:n - 1]] * 3), axis=0, padtype=None)[n - 1:2 * n - 1]
        np.testing.assert_array_equal(ZeroPhaseLowPass(cutoff, 2, dt, "periodic")(x), want)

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
        want = filtfilt(b, a, np.concatenate([x[:n]] * 3), axis=0, padtype=None)[n : 2 * n + 1]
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


@pytest.mark.parametrize(
    "order, cutoff, n", [(1, 3.0, 2001), (2, 15.0, 1001), (2, 2.0, 1001), (3, 60.0, 501), (4, 15.0, 1001)]
)
def test_compiled_gust_q_filter_is_scipys(order, cutoff, n):
    """The compiled Gustafsson edges (two matrices made once, then products) give
    ``scipy.signal.filtfilt(method="gust")``: the same least-squares initial conditions, to
    rounding (lstsq against a pseudo-inverse: 5e-13 of the largest value at fourth order)."""
    from scipy.signal import butter, filtfilt

    dt = 1e-3
    x = np.random.default_rng(n + order).standard_normal((n, 5)).cumsum(axis=0)
    b, a = butter(order, cutoff / (0.5 / dt))
    want = filtfilt(b, a, x, axis=0, method="gust")
    got = ZeroPhaseLowPass(cutoff, order, dt, "gust")(x)
    np.testing.assert_allclose(got, want, rtol=0, atol=2e-12 * np.abs(want).max())
    # and it is not the naive forward-backward pass: the edges matter
    naive = filtfilt(b, a, x, axis=0, padtype=None)
    assert np.abs(naive - want).max() > 1e3 * np.abs(got - want).max()


@pytest.mark.parametrize("cutoff", [2.0, 5.0, 15.0, 60.0])
def test_periodic_q_filter_run_in_forgets_its_start(cutoff):
    """The periodic filter starts ``periodic_run_in`` samples before the period: by then the
    filter's response to its start (its impulse response) has decayed below PERIODIC_FORGET
    of its peak; a filter too slow for that within a period runs in over a whole period, which
    is three periods end to end, bit for bit."""
    from scipy.signal import butter, filtfilt, lfilter

    from rehab_ilc.control.learning import PERIODIC_FORGET, periodic_run_in

    dt, n = 1e-3, 1001
    b, a = butter(2, cutoff / (0.5 / dt))
    run = periodic_run_in(a / a[0], n - 1)
    h = lfilter(b, a, np.r_[1.0, np.zeros(4 * n)])
    if run < n - 1:
        assert np.abs(h[run:]).max() < 10 * PERIODIC_FORGET * np.abs(h).max()
        assert np.abs(h[run // 2 :]).max() > PERIODIC_FORGET * np.abs(h).max()  # and not far longer than needed
    else:
        x = np.random.default_rng(1).standard_normal((n, 2))
        want = filtfilt(b, a, np.concatenate([x[: n - 1]] * 3), axis=0, padtype=None)[n - 1 : 2 * n - 1]
        np.testing.assert_array_equal(ZeroPhaseLowPass(cutoff, 2, dt, "periodic")(x), want)


# what the session is configured with below: an odd order and a cut-off of no preset's, so
# that a filter built from a default or a preset's numbers cannot pass for it
CUTOFF, ORDER, DT = 7.5, 3, 1e-3


@pytest.mark.parametrize(
    "edges, exercise, used",
    [
        ("odd", [], "odd"),
        ("periodic", [], "periodic"),
        ("gust", [], "gust"),
        ("auto", [], "periodic"),  # the paper's sinusoid ends as it starts
        ("auto", ["trajectory.kind='minimum_jerk'"], "gust"),
    ],
)
def test_the_session_filters_with_the_configured_butterworth(edges, exercise, used):
    """The Q-filter a session applies between trials is scipy's Butterworth of the configured
    order and cut-off (``butter(order, cutoff / (0.5 / dt))``) under the configured edges:

    * the coefficients the compiled step runs on (``Member.learning_constants``) are scipy's,
      with lfilter's steady-state initial conditions, and the edges' code is the one asked for;
    * a PID-ILC session's second feedforward is ``filtfilt`` of the first trial's update
      (recomputed from its logged errors), with those edges.
    """
    from scipy.signal import butter, filtfilt, lfilter_zi

    from rehab_ilc.control.learning_kernels import QF_CODES
    from rehab_ilc.io.config import load_config
    from rehab_ilc.simulation.member import Member
    from rehab_ilc.simulation.session import simulate

    cfg = load_config(
        preset="paper",
        overrides=[
            "controller.kind='pid_ilc'",
            f"simulation.dt={DT}",
            "simulation.iterations=2",
            f"controller.q_filter_cutoff={CUTOFF}",
            f"controller.q_filter_order={ORDER}",
            f"controller.q_filter_edges='{edges}'",
            *exercise,
        ],
    )
    b, a = butter(ORDER, CUTOFF / (0.5 / DT))
    assert a[0] == 1.0 and len(a) == ORDER + 1
    code, b_c, a_c, zi_c = Member(cfg).learning_constants().q_filter[:4]
    assert code == QF_CODES[used]
    np.testing.assert_allclose(b_c, b, rtol=1e-13, atol=0)
    np.testing.assert_allclose(a_c, a, rtol=1e-13, atol=0)
    np.testing.assert_allclose(zi_c, lfilter_zi(b, a), rtol=1e-12, atol=0)

    r = simulate(cfg)
    assert not r.diverged
    first, second = r.trials
    c = cfg.controller
    raw = pid_ilc_update(first.u_ff, first.e_meas, first.ed_meas, DT, c.l_p, c.l_i, c.l_d, c.lookahead, None)
    if used == "odd":
        want = filtfilt(b, a, raw, axis=0)
    elif used == "gust":
        want = filtfilt(b, a, raw, axis=0, method="gust")
    else:  # one period of a periodic signal: the middle of three periods end to end
        m = raw.shape[0] - 1
        want = filtfilt(b, a, np.concatenate([raw[:m]] * 3), axis=0, padtype=None)[m : 2 * m + 1]
    np.testing.assert_allclose(second.u_ff, want, rtol=0, atol=1e-12 * np.abs(want).max())
    # and the filter did something: the update has content above the cut-off
    assert np.abs(raw - want).max() > 1e-3 * np.abs(want).max()


def test_the_q_filter_follows_each_sessions_own_exercise():
    """Under ``q_filter_edges = "auto"`` two sessions alike in all but the exercise filter
    differently: a closed one with periodic edges, a reach with Gustafsson's. A set-up they
    share (keyed on config sections, as a batch's members share one) must not hand the reach
    the closed exercise's filter: a session's numbers may not depend on what ran before it."""
    from rehab_ilc.control.learning_kernels import QF_GUST, QF_PERIODIC
    from rehab_ilc.io.config import load_config
    from rehab_ilc.simulation.batch import simulate_batch
    from rehab_ilc.simulation.member import Member, Setup
    from rehab_ilc.simulation.session import simulate

    over = ["simulation.iterations=3"]
    closed = load_config(preset="robust", overrides=over)
    reach = load_config(preset="robust", overrides=over + ["trajectory.kind='minimum_jerk'"])
    alone = simulate(reach).iterations
    shared = Setup()
    assert Member(closed, shared).learning_constants().q_filter.edges == QF_PERIODIC
    assert Member(reach, shared).learning_constants().q_filter.edges == QF_GUST
    assert simulate_batch([closed, reach]).sessions[1].iterations == alone

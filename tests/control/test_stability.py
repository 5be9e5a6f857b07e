"""The sampled-loop check: refuse what a loop at dt cannot carry, pass what it can."""

import itertools
import re
import warnings

import numpy as np
import pytest

from rehab_ilc.control.stability import StabilityError, check_stability, largest_stable_beta, sampled_pid_radius
from rehab_ilc.io.config import load_config
from rehab_ilc.simulation.session import simulate
from rehab_ilc.trajectories import build_trajectory


def report(overrides, preset="paper", mode="off"):
    cfg = load_config(preset=preset, overrides=overrides)
    return check_stability(cfg, build_trajectory(cfg.trajectory, cfg.simulation.dt), cfg.arm_model(), mode)


def test_sampled_radius_matches_the_textbook_bound():
    """A sampled D loop on a pure inertia is stable iff kd dt / m < 2 (kp -> 0)."""
    m, dt = 0.2, 1e-3
    assert sampled_pid_radius(1e-9, 0.99 * 2 * m / dt, 0, m, dt) < 1
    assert sampled_pid_radius(1e-9, 1.01 * 2 * m / dt, 0, m, dt) > 1


def test_radius_agrees_with_simulating_the_loop():
    """Iterate the sampled loop itself: growth or decay must match the computed radius."""
    for kd in (50.0, 150.0):
        m, dt, kp = 0.1, 1e-3, 8.0
        x, v = 1.0, 0.0
        for _ in range(3000):
            u = -kp * x - kd * v
            x, v = x + dt * v + dt * dt / (2 * m) * u, v + dt / m * u
        rho = sampled_pid_radius(kp, kd, 0.0, m, dt)
        assert (abs(x) > 1.0) == (rho > 1.0)


def test_paper_preset_passes_and_1ms_is_refused():
    assert report([]).stable
    r = report(["simulation.dt=1e-3"])
    assert not r.stable and r.kd_eff > 600
    with pytest.raises(StabilityError, match="cannot carry"):
        report(["simulation.dt=1e-3"], mode="error")
    with pytest.warns(RuntimeWarning):
        report(["simulation.dt=1e-3"], mode="warn")


def test_robust_preset_passes():
    assert report([], preset="robust").stable


def test_boundary_layer_gain_counts():
    """beta_max / eps is a derivative gain: a large beta bound with a thin layer is refused."""
    assert report([], preset="robust").stable
    assert not report(["controller.theta_bound=[60,60,40,10,20]"], preset="robust").stable


def test_large_pd_gain_refused():
    assert not report(["controller.kind='pd'", "controller.kd=[200,200]", "simulation.dt=1e-3"]).stable


def test_pid_ilc_learning_gain_checked():
    assert report(["controller.kind='pid_ilc'", "simulation.dt=1e-3"]).stable
    r = report(["controller.kind='pid_ilc'", "controller.l_d=[150,150]", "simulation.dt=1e-3"])
    assert r.ilc_radius > 1 and not r.stable


# --- the check against the sessions it is about -------------------------------------------
#
# A refused configuration is forced to run (simulation.stability_check = "warn") and judged by
# what it does. "Converges" means, after the trials run:
#   1. no trial diverged (simulation.max_error, or a non-finite state);
#   2. the last trial's RMS position error is within the 0.2 deg bar on both joints;
#   3. the loop does not chatter: the sampling-rate part of the last trial's measured velocity
#      error, (e'_{i+1} - 2 e'_i + e'_{i-1}) / 4 (the amplitude of a (-1)^i oscillation), has an
#      RMS over every 50 ms window (both joints) below half the boundary layer, eps / 2.
# Criterion 3 is the one a refused boundary layer fails: inside the layer beta/eps is a
# derivative gain, outside it is none, so the sampled loop's unstable mode cannot grow past the
# layer; it settles into an oscillation at half the sampling rate that swings e' through the
# layer (amplitude of the order of eps; the torque alternates by the order of beta) while the
# position error, an integral of it, stays small. An alternating sequence of amplitude A has
# RMS A, so the bar is a swing of half the layer either way. Over the grid below (seeds 1-3)
# the stable loops leave at most 0.41 eps there (sensor noise, amplified near the boundary),
# the refused ones at least 1.15 eps.

ROBUST_EPS = 0.05  # rad/s, the robust preset's boundary layer


def _alternating(x):
    return (x[2:] - 2 * x[1:-1] + x[:-2]) / 4


def chatter(result) -> float:
    """rad/s: criterion 3's measure, the largest 50 ms RMS of the last trial's sampling-rate e'."""
    dt = result.config.simulation.dt
    w = round(0.05 / dt)
    power = np.sum(_alternating(result.trials[-1].ed_meas) ** 2, axis=1)
    return float(np.sqrt(np.convolve(power, np.ones(w) / w, "valid").max()))


def converged(result) -> tuple[bool, str]:
    """Criteria 1-3, and what was measured (for the assertion messages)."""
    if result.diverged:
        return False, f"diverged {result.diverged_at}"
    rms = np.degrees(result.iterations[-1]["rms_error"])
    c = chatter(result)
    ok = bool(np.all(rms <= 0.2) and c < result.config.controller.eps / 2)
    return ok, f"RMS {rms.round(3).tolist()} deg, chatter {c:.4f} rad/s"


def session(overrides, iterations=200, preset="robust"):
    """The session forced past the check, keeping the first and last trials' time series."""
    cfg = load_config(
        preset=preset,
        overrides=[
            *overrides,
            f"simulation.iterations={iterations}",
            "simulation.keep_trials='ends'",
            "simulation.stability_check='warn'",
        ],
    )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # the refusal, turned into a warning
        return simulate(cfg)


def beta_limit(overrides, preset="robust"):
    cfg = load_config(preset=preset, overrides=overrides)
    return largest_stable_beta(cfg, build_trajectory(cfg.trajectory, cfg.simulation.dt), cfg.arm_model())


def refusal(overrides, preset="robust") -> str:
    with pytest.raises(StabilityError) as info:
        report(overrides, preset=preset, mode="error")
    return str(info.value)


def test_refusal_names_the_bound_on_beta_and_a_value_that_passes():
    msg = refusal(["controller.theta_bound=[60,60,40,10,20]"])
    assert "cannot carry" in msg
    beta = float(re.search(r"controller\.theta_bound\[4\] <= ([0-9.]+)", msg).group(1))
    eps = float(re.search(r"controller\.eps >= ([0-9.]+) rad/s", msg).group(1))
    assert report([f"controller.theta_bound=[60,60,40,10,{beta}]"], preset="robust").stable
    assert report(["controller.theta_bound=[60,60,40,10,20]", f"controller.eps={eps}"], preset="robust").stable
    # the advice is the limit, rounded down to 3 digits: a little more is refused
    limit = beta_limit(["controller.theta_bound=[60,60,40,10,20]"])
    assert beta <= limit < beta + 0.01
    assert not report([f"controller.theta_bound=[60,60,40,10,{limit * 1.001}]"], preset="robust").stable
    # a scalar bound: the advice spells out the vector
    vector = re.search(r"theta_bound = (\[[^]]*\])", refusal(["controller.theta_bound=20"])).group(1)
    assert report([f"controller.theta_bound={vector}"], preset="robust").stable
    # when the loop fails without the boundary layer, no bound on beta would pass: the other gains
    msg = refusal(["controller.kd=[100,100]"])
    assert "theta_bound[4] <=" not in msg and "controller.kd" in msg


def test_beta_reaches_a_refused_bound_and_the_loop_chatters():
    """The robust preset with a bound of 20 on beta: what the check assumes is what happens.

    beta starts well below the 4.16 the 1 ms loop carries (its first trial leaves it at about
    2); the first trials' errors take it past that where the inertia is smallest, and from there
    the layer's oscillation drives it (its update sat(e'/eps) e' is never negative) to the
    bound. The position error stays inside the 0.2 deg bar throughout: only the chatter shows.
    (The bound the refusal advises, 4.15, is the stability boundary itself, with no margin:
    the grid below shows bounds 15 % inside it converging.)
    """
    limit = beta_limit([])
    r = session(["controller.theta_bound=[60,60,40,10,20]"])
    assert not r.stability.stable and r.stability.beta_limit == pytest.approx(limit)
    assert r.trials[0].theta[:, -1].max() < 0.6 * limit
    beta = r.trials[-1].theta[:, -1]
    assert beta.max() == pytest.approx(20.0) and np.mean(beta > 0.999 * 20.0) > 0.2
    ok, what = converged(r)
    assert not ok and chatter(r) > 4 * ROBUST_EPS, what
    assert np.all(np.degrees(r.iterations[-1]["rms_error"]) < 0.2)  # the bar alone would pass it


# kd x Gamma x dt around the boundary, and for each the bound on beta at fractions of the
# largest the check passes (the preset's bound when no bound passes: kd or Gamma alone too large)
GRID_KD, GRID_GAMMA, GRID_DT, GRID_F = (8.0, 30.0, 100.0), (1.0, 3.0), (1e-3, 1.5e-3, 2e-3), (0.5, 0.85, 1.3, 3.0)


def _grid():
    for kd, g, dt in itertools.product(GRID_KD, GRID_GAMMA, GRID_DT):
        base = [
            f"controller.kd=[{kd},{kd}]",
            f"simulation.dt={dt}",
            f"controller.gamma=[{10 * g},{10 * g},{0.5 * g},{0.5 * g},{g}]",
        ]
        limit = beta_limit(base)
        for f in GRID_F if limit else (None,):
            yield base, limit, f, (f * limit if limit else 1.0)


def test_refused_means_fails_and_accepted_means_converges_over_a_grid():
    """Both sides of the boundary, in every direction: kd, Gamma, dt and the bound on beta.

    200 trials of the robust preset (its noise, seed 1) at each point. Every refused point
    fails criterion 3 or diverges, every accepted one meets 1-3, and at every point with a
    boundary layer that the check counts beta reaches its bound in the last trial: the worst
    case it assumes is the case that runs. The nearest points are 15 % inside and 30 % outside
    the largest bound that passes; the check's boundary is sharper than that (on the robust
    preset, which it passes up to 4.158, criterion 3 fails from between 4.2 and 4.3 on).

    Criterion 3 is judged on the last trial, once beta has gone where it goes: 15 % inside
    the boundary the sampling-rate mode is lightly damped, and single trials' noise can reach
    the bar on the way (up to 0.84 eps in trials 50-200 at kd 30, dt 2 ms, seed 2).

    The grid's shortest period is 1 ms: at 0.5 ms a quiet session never takes beta to where
    the loop fails (test_a_quiet_session_can_stay_below_a_refused_bound).
    """
    wrong = []
    for base, limit, f, bound in _grid():
        r = session([*base, f"controller.theta_bound=[60,60,40,10,{bound:.6g}]"])
        ok, what = converged(r)
        refused = not r.stability.stable
        if refused == ok:
            wrong.append(f"{base} bound {bound:.4g} (x{f} of {limit}): refused={refused}, {what}")
        if limit and not r.diverged and r.trials[-1].theta[:, -1].max() < 0.999 * bound:
            wrong.append(f"{base} bound {bound:.4g}: beta stayed at {r.trials[-1].theta[:, -1].max():.4g}")
    assert not wrong, "\n".join(wrong)


def test_a_quiet_session_can_stay_below_a_refused_bound():
    """Where the check is conservative: at 0.5 ms the loop carries beta up to about 9.9, but a
    quiet session's errors leave beta near 5 (forgetting against the first trials' errors), so a
    refused bound of 20 runs 200 trials clean. A non-repeating disturbance (5 N m, 3 Hz) that
    keeps the errors up takes beta past 9.9 and the loop chatters; a bound the check passes
    (0.8 of the largest) does not, under the same disturbance (whose position error is above the bar for both:
    criterion 3 alone decides here)."""
    half = ["simulation.dt=5e-4"]
    limit = beta_limit(half)
    quiet = session([*half, "controller.theta_bound=[60,60,40,10,20]"])
    assert not quiet.stability.stable
    ok, what = converged(quiet)
    assert ok and quiet.trials[-1].theta[:, -1].max() < 0.7 * limit, what
    shaken = ["disturbance.nonrepeating_std=[5,5]", "disturbance.nonrepeating_cutoff=3"]
    r = session([*half, *shaken, "controller.theta_bound=[60,60,40,10,20]"])
    assert r.trials[-1].theta[:, -1].max() > limit and chatter(r) > ROBUST_EPS / 2
    r = session([*half, *shaken, f"controller.theta_bound=[60,60,40,10,{0.8 * limit:.6g}]"])
    assert r.stability.stable and chatter(r) < ROBUST_EPS / 2


def _unchecked(cfg, section, **values):
    """``cfg`` with ``values`` in ``section`` as given, past validation (what the check must survive)."""
    return cfg.model_copy(update={section: getattr(cfg, section).model_copy(update=values)})


@pytest.mark.parametrize(
    "preset, section, values",
    [
        ("robust", "controller", {"eps": 5e-324}),  # beta/eps overflows to inf
        ("robust", "controller", {"eps": 1e-300}),
        ("robust", "controller", {"theta_bound": 1.7e308}),
        ("paper", "controller", {"kp": [1.7e308, 1.7e308]}),
        ("paper", "controller", {"kd": [1.7e308, 1.7e308]}),
        ("paper", "controller", {"kind": "pid_ilc", "l_p": [1.7e308, 1.7e308]}),
    ],
)
def test_gains_past_what_a_float_holds_are_refused_not_a_crash(preset, section, values):
    """A gain that overflows (or a layer, a lag too thin to compute with) is a loop nothing
    carries: refused in one line as any other, never a LinAlgError."""
    cfg = _unchecked(load_config(preset=preset), section, **values)
    traj = build_trajectory(cfg.trajectory, cfg.simulation.dt)
    r = check_stability(cfg, traj, cfg.arm_model(), mode="off")
    assert not r.stable
    with pytest.raises(StabilityError, match="cannot carry|too large") as err:
        check_stability(cfg, traj, cfg.arm_model(), mode="error")
    assert "\n" not in str(err.value) and len(str(err.value)) < 2000


def test_a_lag_far_shorter_than_the_period_is_the_ideal_loop():
    ideal = sampled_pid_radius(300.0, 25.0, 200.0, 0.1, 1e-3)
    for lag in (1e-12, 1e-300, 5e-324):
        assert sampled_pid_radius(300.0, 25.0, 200.0, 0.1, 1e-3, lag=lag) == pytest.approx(ideal, rel=1e-6)
    cfg = load_config(preset="impedance-pam")
    thin = _unchecked(cfg, "actuator", compensation_filter=5e-324)
    traj = build_trajectory(cfg.trajectory, cfg.simulation.dt)
    assert check_stability(thin, traj, cfg.arm_model(), mode="off").spectral_radius < 1


@pytest.mark.parametrize("eps", ["5e-324", "1e-300", "1e-7", "101"])
def test_a_boundary_layer_outside_its_range_is_refused_naming_it(eps):
    from rehab_ilc.io.config import ConfigError

    with pytest.raises(ConfigError, match=r"^controller\.eps: Input should be (greater|less) than or equal to"):
        load_config(preset="robust", overrides=[f"controller.eps={eps}"])

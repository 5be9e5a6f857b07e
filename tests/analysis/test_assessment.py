"""Assessment metrics: SPARC and LDLJ against the authors' own implementation and published
values, their orderings and invariances; the other metrics against closed forms and known
parameters; and the one-line errors on bad input."""

import json
import math

import numpy as np
import pytest

from rehab_ilc.analysis.assessment import (
    PassiveImpedance,
    assess_repetition,
    interaction_force,
    ldlj,
    passive_impedance,
    patient_work,
    range_of_motion,
    sparc,
    spasticity_index,
    tracking_error,
)


def min_jerk_speed(t, amp=1.0, dur=1.0, start=0.0):
    """Speed of a minimum-jerk point-to-point movement of ``amp`` over ``dur`` s from ``start``
    (Flash & Hogan 1985): ``amp/dur (30 s^2 - 60 s^3 + 30 s^4)``, ``s = (t - start)/dur``, 0 outside."""
    s = np.clip((np.asarray(t) - start) / dur, 0.0, 1.0)
    return amp / dur * (30 * s**2 - 60 * s**3 + 30 * s**4)


def _signals(fs, rng):
    """Test speed profiles sampled at ``fs``: smooth, with a second sub-movement, with tremor, noisy."""
    t = np.arange(0.0, 1.6, 1.0 / fs)
    smooth = min_jerk_speed(t, 0.3, 1.2, 0.2)
    two = min_jerk_speed(t, 0.2, 0.8, 0.1) + min_jerk_speed(t, 0.15, 0.8, 0.6)
    tremor = np.abs(smooth + 0.03 * np.sin(2 * np.pi * 6.0 * t) * (smooth > 0))
    noisy = np.abs(smooth + 0.01 * rng.standard_normal(t.size))
    return {"smooth": smooth, "two sub-movements": two, "tremor": tremor, "noisy": noisy}


# ---------------------------------------------------------------- the reference implementation


def test_published_values_of_the_reference_examples():
    """The reference code's documented examples (a Gaussian speed profile at 100 Hz): SPARC
    -1.41403, dimensionless jerk -335.74684 and so LDLJ -5.81636, published to 5 decimals."""
    t = np.arange(-1, 1, 0.01)
    move = np.exp(-5 * t**2)
    assert sparc(move, fs=100.0) == pytest.approx(-1.41403, abs=5e-6)
    assert ldlj(move, fs=100.0) == pytest.approx(-5.81636, abs=5e-6)
    assert ldlj(move, fs=100.0) == pytest.approx(-math.log(335.74684), abs=5e-6)


@pytest.mark.parametrize("fs", [50.0, 100.0, 333.0, 1000.0])
def test_sparc_and_ldlj_match_the_authors_implementation(fs, rng):
    """``monalysa`` (by Balasubramanian et al., the same code as the paper's repository) agrees
    to 1e-6 on every test signal at every sampling rate, with default and other parameters."""
    ref = pytest.importorskip("monalysa.quality.smoothness")
    for name, v in _signals(fs, rng).items():
        assert sparc(v, fs) == pytest.approx(ref.sparc(v, fs)[0], abs=1e-6), name
        for padlevel, fc, amp_th in [(2, 10.0, 0.05), (6, 5.0, 0.1), (4, 20.0, 0.02)]:
            if fc > fs / 2:
                continue
            ours = sparc(v, fs, padlevel=padlevel, fc=fc, amp_th=amp_th)
            assert ours == pytest.approx(ref.sparc(v, fs, padlevel, fc, amp_th)[0], abs=1e-6), (name, padlevel)
        assert ldlj(v, fs) == pytest.approx(ref.log_dimensionless_jerk(v, fs, data_type="vel"), abs=1e-6), name
        accl = np.gradient(v, 1.0 / fs)
        expected = ref.log_dimensionless_jerk(accl, fs, data_type="accl")
        assert ldlj(accl, fs, data_type="accl") == pytest.approx(expected, abs=1e-6), name


def test_ldlj_of_jerk_data_closed_form():
    """For jerk data the duration enters as T^-1: a constant jerk c over n samples gives
    T^-1 / c^2 * c^2 T = 1, so LDLJ = 0; doubling the jerk on half the samples gives
    -ln((4 n/2 + n/2) / (4 n)) = -ln(5/8)."""
    assert ldlj(np.full(200, 3.0), 100.0, data_type="jerk") == pytest.approx(0.0, abs=1e-12)
    j = np.r_[np.full(100, 2.0), np.full(100, 1.0)]
    assert ldlj(j, 50.0, data_type="jerk") == pytest.approx(-math.log(5 / 8), abs=1e-12)


def test_ldlj_duration_is_n_over_fs():
    """The reference scales by T = n/fs (not (n-1)/fs): a parabola's second difference is a
    constant, so LDLJ has a closed form to check the duration against."""
    n, fs = 101, 100.0
    x = np.arange(n, dtype=float)
    v = x * (n - 1 - x)  # diff twice: -2 per sample^2
    peak = v.max()
    jerk_cost = (n - 2) * (2 * fs**2) ** 2 / fs
    assert ldlj(v, fs) == pytest.approx(-math.log((n / fs) ** 3 / peak**2 * jerk_cost), abs=1e-12)


# ---------------------------------------------------------------- orderings and invariances


@pytest.mark.parametrize("fs", [100.0, 1000.0])
def test_a_smooth_movement_scores_higher_than_one_with_submovements_or_tremor(fs, rng):
    sig = _signals(fs, rng)
    for worse in ("two sub-movements", "tremor"):
        assert sparc(sig["smooth"], fs) > sparc(sig[worse], fs), worse
        assert ldlj(sig["smooth"], fs) > ldlj(sig[worse], fs), worse
    # a single minimum-jerk movement is near SPARC's smooth end (about -1.4 to -1.6)
    assert -1.7 < sparc(sig["smooth"], fs) < -1.3


def test_smoothness_is_independent_of_amplitude(rng):
    """Both measures are dimensionless: scaling the speed leaves them unchanged (to rounding)."""
    fs = 200.0
    for v in _signals(fs, rng).values():
        for k in (1e-3, 0.5, 7.0, 1e3):
            assert sparc(k * v, fs) == pytest.approx(sparc(v, fs), rel=1e-12)
            assert ldlj(k * v, fs) == pytest.approx(ldlj(v, fs), rel=1e-12)


def test_smoothness_is_independent_of_duration():
    """The same movement made 0.5 to 4 times as long (so with as many more samples at the same
    rate) has the same SPARC: to 1e-8 when the padded FFT length grows with the sample count
    (measured 4e-10), and within the spectral resolution otherwise (the bins sit at other
    normalised frequencies; measured at most 2.5e-3 relative). LDLJ is duration-free up to its
    finite differences and its ``T = n / fs``: measured within 0.018 of about -7.5."""
    fs = 200.0

    def movement(scale):
        t = np.arange(0.0, 1.5 * scale, 1.0 / fs)
        return min_jerk_speed(t, 0.3, scale, 0.25 * scale) + min_jerk_speed(t, 0.1, 0.6 * scale, 0.7 * scale)

    base, base_ldlj = sparc(movement(1.0), fs), ldlj(movement(1.0), fs)
    for scale in (0.5, 2.0, 4.0):  # 150, 600, 1200 samples against 300: nfft scales with them
        assert sparc(movement(scale), fs) == pytest.approx(base, rel=1e-8), scale
    for scale in (0.7, 1.3, 1.5, 3.0):
        assert sparc(movement(scale), fs) == pytest.approx(base, rel=5e-3), scale
    for scale in (0.5, 0.7, 1.3, 1.5, 2.0, 3.0, 4.0):
        assert ldlj(movement(scale), fs) == pytest.approx(base_ldlj, abs=0.03), scale


# ---------------------------------------------------------------- bad input


@pytest.mark.parametrize(
    ("call", "message"),
    [
        (lambda: sparc(np.ones(10), -1), "sparc: fs must be > 0, got -1"),
        (lambda: sparc(np.ones(2), 100.0), "sparc: speed must be a 1-D array of at least 3 samples, got shape (2,)"),
        (lambda: sparc(np.ones((5, 2)), 100.0), "sparc: speed must be a 1-D array of at least 3 samples"),
        (lambda: sparc(np.zeros(10), 100.0), "sparc: speed must not be identically zero"),
        (lambda: sparc(np.ones(10), 100.0, fc=60.0), "sparc: fc must be in (0, fs/2] = (0, 50] Hz, got 60"),
        (lambda: sparc(np.ones(10), 100.0, amp_th=1.5), "sparc: amp_th must be in (0, 1), got 1.5"),
        (lambda: sparc(np.ones(10), 100.0, padlevel=-1), "sparc: padlevel must be an integer >= 0, got -1"),
        (lambda: sparc(np.r_[1.0, np.nan, 1.0], 100.0), "sparc: speed must be finite"),
        (lambda: ldlj(np.ones(10), 100.0, data_type="pos"), "ldlj: data_type must be one of 'speed', 'accl', 'jerk'"),
        (lambda: ldlj(np.ones(10), 0.0), "ldlj: fs must be > 0, got 0.0"),
        (lambda: ldlj([1.0, 2.0], 100.0), "ldlj: speed must be a 1-D array of at least 3 samples"),
        (lambda: ldlj(np.zeros(5), 100.0), "ldlj: speed must not be identically zero"),
        (lambda: range_of_motion(np.ones((4, 3))), "range_of_motion: q must be an (n, 2) array with n >= 1"),
        (lambda: tracking_error(np.ones((4, 2)), np.ones((5, 2))), "tracking_error: q, q_des must have the same"),
        (lambda: interaction_force(np.ones(4)), "interaction_force: force must be an (n, 2) array"),
        (lambda: patient_work(np.ones((4, 2)), np.ones((4, 2)), 0), "patient_work: dt must be > 0, got 0"),
        (lambda: passive_impedance(np.ones((9, 2)), np.ones((9, 2)), np.ones((9, 2)), rest=[0.0]), "rest must be 2"),
        (lambda: spasticity_index(np.ones(4), np.ones(4), threshold=-1.0), "threshold must be >= 0 rad/s, got -1.0"),
        (lambda: spasticity_index(np.ones(4), np.ones(5)), "spasticity_index: qd, tau must have the same number"),
        (lambda: assess_repetition([0, 1, 1], np.ones((3, 2)), np.ones((3, 2)), np.ones((3, 2))), "t must be strictly"),
    ],
)
def test_bad_input_raises_a_one_line_error_naming_the_argument(call, message):
    with pytest.raises(ValueError) as info:
        call()
    assert message in str(info.value)
    assert "\n" not in str(info.value)


def test_a_spectrum_with_nothing_above_the_threshold_within_fc_is_refused():
    """A fast oscillation whose spectrum within fc never reaches amp_th (a signed signal)."""
    t = np.arange(0, 1, 0.001)
    with pytest.raises(ValueError, match=r"^sparc: no spectral component up to fc = 10 Hz reaches amp_th = 0.05$"):
        sparc(np.sin(2 * np.pi * 200 * t), 1000.0)


def test_ldlj_of_a_jerk_free_profile_is_infinite():
    assert ldlj(np.full(20, 0.4), 100.0) == math.inf
    assert ldlj(np.arange(20.0), 100.0) == math.inf  # exact: integer steps


# ---------------------------------------------------------------- range, error, force, work


def test_range_of_motion_tracking_error_and_force_closed_forms():
    t = np.linspace(0.0, 2.0, 2001)
    q = np.column_stack([0.2 + 0.5 * np.sin(np.pi * t), -0.4 * t])
    np.testing.assert_allclose(range_of_motion(q), [1.0, 0.8], atol=1e-12)  # 0.7 at t = 0.5, -0.3 at t = 1.5
    e = np.column_stack([0.01 * np.ones_like(t), 0.03 * np.where(t < 1.0, 1.0, -1.0)])
    err = tracking_error(q, q + e)
    np.testing.assert_allclose(err["rms"], [0.01, 0.03], rtol=1e-12)
    np.testing.assert_allclose(err["max"], [0.01, 0.03], rtol=1e-12)
    # a 5 N force rotating during the first second, none after
    ang = 2 * np.pi * t
    force = 5.0 * np.column_stack([np.cos(ang), np.sin(ang)]) * (t <= 1.0)[:, None]
    inter = interaction_force(force)
    assert inter["peak"] == pytest.approx(5.0, rel=1e-12)
    assert inter["rms"] == pytest.approx(5.0 * math.sqrt(np.count_nonzero(t <= 1.0) / t.size), rel=1e-12)
    assert interaction_force([[3.0, 4.0], [0.0, 0.0]]) == {"peak": 5.0, "rms": pytest.approx(5.0 / math.sqrt(2))}


def test_patient_work_closed_forms():
    dt, n = 1e-3, 2001
    # viscous assistance tau = c qd at constant speed w: W = c w^2 T exactly
    qd = np.column_stack([np.full(n, 0.7), np.full(n, -1.1)])
    tau = np.array([2.0, 0.5]) * qd
    np.testing.assert_allclose(patient_work(tau, qd, dt), [2.0 * 0.49 * 2.0, 0.5 * 1.21 * 2.0], rtol=1e-12)
    # tau = a qd with qd = w cos(w t) over whole periods: W = a w^2 T / 2 (trapezoid is exact
    # to rounding on a periodic trigonometric polynomial sampled over whole periods)
    t = np.arange(n) * dt
    w = 2 * np.pi * 2.0
    qd = np.column_stack([w * np.cos(w * t), 0.5 * w * np.sin(w * t)])
    tau = np.column_stack([1.5 * qd[:, 0], -0.8 * qd[:, 1]])
    np.testing.assert_allclose(patient_work(tau, qd, dt), [1.5 * w**2, -0.8 * 0.25 * w**2], rtol=1e-9)


# ---------------------------------------------------------------- passive impedance, spasticity


def _passive_stretches(rng, k, b, q0, noise):
    """Slow sinusoidal stretches of both joints at two frequencies, and the passive torque."""
    t = np.arange(0.0, 20.0, 0.01)
    q = np.column_stack([0.6 * np.sin(0.5 * t) + 0.2 * np.sin(1.3 * t), 0.4 * np.sin(0.7 * t + 1.0) - 0.3])
    qd = np.column_stack([0.3 * np.cos(0.5 * t) + 0.26 * np.cos(1.3 * t), 0.28 * np.cos(0.7 * t + 1.0)])
    tau = -k * (q - q0) - b * qd + noise * rng.standard_normal(q.shape)
    return q, qd, tau


K, B, Q0 = np.array([4.0, 2.5]), np.array([0.35, 0.2]), np.array([0.3, -0.5])


def test_passive_impedance_is_exact_without_noise(rng):
    q, qd, tau = _passive_stretches(rng, K, B, Q0, noise=0.0)
    fit = passive_impedance(q, qd, tau)
    assert isinstance(fit, PassiveImpedance)
    np.testing.assert_allclose(fit.stiffness, K, rtol=1e-10)
    np.testing.assert_allclose(fit.damping, B, rtol=1e-10)
    np.testing.assert_allclose(fit.rest, Q0, rtol=1e-10)
    np.testing.assert_allclose(fit.r2, 1.0, atol=1e-12)
    np.testing.assert_allclose(fit.torque(q, qd), tau, atol=1e-10)
    known = passive_impedance(q, qd, tau, rest=Q0)
    np.testing.assert_allclose(known.stiffness, K, rtol=1e-10)
    np.testing.assert_allclose(known.damping, B, rtol=1e-10)
    np.testing.assert_array_equal(known.rest, Q0)
    # a weak limb: torques of a few hundredths of a N m (a spread below 1 in any unit) fit as well
    weak = passive_impedance(q, qd, tau * 1e-3)
    np.testing.assert_allclose(weak.stiffness, K * 1e-3, rtol=1e-10)
    np.testing.assert_allclose(weak.r2, 1.0, atol=1e-12)


def test_passive_impedance_recovers_the_parameters_from_noisy_torque(rng):
    """2000 samples with 0.05 N m torque noise. Over 200 noise draws the estimates' standard
    deviations were 2e-3 and 4e-3 N m/rad (K), 4e-3 and 5e-3 N m s/rad (B), 3e-4 and 6e-4 rad
    (q0), as sigma / (sqrt(n) std(regressor)) predicts; the tolerances are more than 5 of them.
    The fit's own R^2 is the noise-limited one, 1 - sigma^2 / var(tau)."""
    noise = 0.05
    q, qd, tau = _passive_stretches(rng, K, B, Q0, noise)
    fit = passive_impedance(q, qd, tau)
    np.testing.assert_allclose(fit.stiffness, K, atol=0.02)
    np.testing.assert_allclose(fit.damping, B, atol=0.03)
    np.testing.assert_allclose(fit.rest, Q0, atol=0.005)
    np.testing.assert_allclose(fit.r2, 1.0 - noise**2 / tau.var(axis=0), atol=2e-3)
    known = passive_impedance(q, qd, tau, rest=Q0)
    np.testing.assert_allclose(known.stiffness, K, atol=0.02)
    np.testing.assert_allclose(known.damping, B, atol=0.03)


def test_passive_impedance_refuses_a_joint_that_does_not_move(rng):
    q, qd, tau = _passive_stretches(rng, K, B, Q0, noise=0.0)
    q[:, 1], qd[:, 1] = 0.2, 0.0
    with pytest.raises(ValueError, match=r"^passive_impedance: q and qd of joint 1 must vary"):
        passive_impedance(q, qd, tau)


def _fast_stretches(rng, extra, threshold, noise):
    """Stretches of both joints, one period each at peak speeds 0.3 to 4 rad/s, with the passive
    torque; joint 0 also resists with ``extra (|qd| - threshold)`` above ``threshold``."""
    q, qd = [], []
    for peak in (0.3, 1.0, 2.0, 3.0, 4.0):
        w = peak / 0.8  # 0.8 rad amplitude
        t = np.arange(0.0, 2 * np.pi / w, 0.002)
        q.append(np.column_stack([0.8 * np.sin(w * t), 0.5 * np.sin(w * t + 0.7)]))
        qd.append(np.column_stack([peak * np.cos(w * t), 0.5 * w * np.cos(w * t + 0.7)]))
    q, qd = np.concatenate(q), np.concatenate(qd)
    passive = -K * (q - Q0) - B * qd
    reflex = np.zeros_like(qd)
    reflex[:, 0] = -extra * np.maximum(np.abs(qd[:, 0]) - threshold, 0.0) * np.sign(qd[:, 0])
    return q, qd, passive, passive + reflex + noise * rng.standard_normal(qd.shape)


def test_spasticity_index_recovers_a_velocity_dependent_term_above_the_threshold(rng):
    """With the passive model removed, the index is the extra slope (exactly without noise);
    without removing anything it is that slope plus the passive damping; a limb with only the
    passive resistance scores 0; nothing above the threshold scores 0."""
    s, th = 1.8, 1.5
    q, qd, passive, tau = _fast_stretches(rng, s, th, noise=0.0)
    assert spasticity_index(qd[:, 0], tau[:, 0], passive[:, 0], threshold=th) == pytest.approx(s, rel=1e-10)
    assert spasticity_index(qd[:, 1], tau[:, 1], passive[:, 1], threshold=th) == pytest.approx(0.0, abs=1e-10)
    reflex_and_damping = tau[:, 0] - passive[:, 0] - B[0] * qd[:, 0]
    assert spasticity_index(qd[:, 0], reflex_and_damping, threshold=th) == pytest.approx(s + B[0], rel=1e-10)
    assert spasticity_index(qd[:, 0], tau[:, 0], passive[:, 0], threshold=10.0) == 0.0
    # noisy torque (0.1 N m), the passive model fitted on the samples below the threshold only:
    # over 200 noise draws the index's standard deviation was 4e-3 N m s/rad on joint 0 and
    # 1.3e-2 on joint 1 (whose fewer samples above the threshold span a narrower range of
    # speeds); the tolerances are more than 5 of them
    q, qd, _, tau = _fast_stretches(rng, s, th, noise=0.1)
    slow = np.all(np.abs(qd) < th, axis=1)
    fit = passive_impedance(q[slow], qd[slow], tau[slow])
    np.testing.assert_allclose(fit.stiffness, K, atol=0.02)
    predicted = fit.torque(q, qd)
    assert spasticity_index(qd[:, 0], tau[:, 0], predicted[:, 0], threshold=th) == pytest.approx(s, abs=0.03)
    assert spasticity_index(qd[:, 1], tau[:, 1], predicted[:, 1], threshold=th) == pytest.approx(0.0, abs=0.07)


def test_spasticity_index_default_threshold_is_a_tenth_of_the_peak_speed():
    qd = np.linspace(-2.0, 2.0, 401)
    tau = -3.0 * qd  # viscous: resistance 3 |qd|, slope 3 at any threshold
    assert spasticity_index(qd, tau) == pytest.approx(3.0, rel=1e-12)
    # resistance that grows only above 0.2 rad/s (10 % of the peak): the default sees slope 1
    tau = -np.maximum(np.abs(qd) - 0.2, 0.0) * np.sign(qd)
    assert spasticity_index(qd, tau) == pytest.approx(1.0, rel=1e-12)
    assert spasticity_index(qd, tau, threshold=0.0) < 1.0


# ---------------------------------------------------------------- the per-repetition summary


def test_assess_repetition_gathers_the_metrics_as_plain_json_values(rng):
    fs = 500.0
    t = np.arange(0.0, 2.0 + 0.5 / fs, 1.0 / fs)
    speed = min_jerk_speed(t, 1.0, 1.6, 0.2)
    # both joints move along the same minimum-jerk profile, so the joint-space speed is it, scaled
    qd = np.column_stack([0.6 * speed, -0.8 * speed])
    q = np.column_stack([0.1 + np.cumsum(qd[:, 0]) / fs, 1.2 + np.cumsum(qd[:, 1]) / fs])
    q_des = q + np.column_stack([0.02 * np.ones_like(t), 0.01 * np.sin(np.pi * t)])
    force = rng.normal(size=q.shape)
    tau_p = 0.4 * qd
    out = assess_repetition(t, q, qd, q_des, force=force, tau_patient=tau_p)
    assert set(out) == {"rom", "rms_error", "max_error", "peak_force", "rms_force", "sparc", "ldlj", "patient_work"}
    json.dumps(out)  # plain floats and lists only
    assert all(type(x) is float for key in ("rom", "rms_error", "max_error", "patient_work") for x in out[key])
    assert all(type(out[key]) is float for key in ("peak_force", "rms_force", "sparc", "ldlj"))
    np.testing.assert_allclose(out["rom"], range_of_motion(q))
    np.testing.assert_allclose(out["rms_error"], tracking_error(q, q_des)["rms"])
    np.testing.assert_allclose(out["max_error"], tracking_error(q, q_des)["max"])
    assert out["peak_force"] == interaction_force(force)["peak"]
    assert out["rms_force"] == interaction_force(force)["rms"]
    assert out["sparc"] == pytest.approx(sparc(speed, fs), rel=1e-9)  # amplitude-free: |(0.6, -0.8)| = 1
    assert out["ldlj"] == pytest.approx(ldlj(np.hypot(qd[:, 0], qd[:, 1]), fs), rel=1e-12)
    np.testing.assert_allclose(out["patient_work"], patient_work(tau_p, qd, 1.0 / fs), rtol=1e-9)
    # without force and torque those keys are absent; fs is taken from t, or given
    short = assess_repetition(t, q, qd, q_des, fs=fs)
    assert set(short) == {"rom", "rms_error", "max_error", "sparc", "ldlj"}
    assert short["sparc"] == pytest.approx(out["sparc"], rel=1e-9)
    # fs from t is (n - 1) / (t[-1] - t[0]). SPARC and LDLJ are free of the time scale but for
    # SPARC's 10 Hz cut-off: a 9.5 Hz tremor at 50 Hz, where the rate moves where the cut falls
    t = np.arange(0.0, 3.0, 1 / 50)
    speed = min_jerk_speed(t, 1.0, 2.0, 0.5) * (1.0 + 0.5 * np.sin(2 * np.pi * 9.5 * t))
    t = t + 4.0  # a repetition recorded mid-session: its clock does not start at 0
    zeros, qd = np.zeros((t.size, 2)), np.column_stack([speed, 0 * speed])
    taken = assess_repetition(t, zeros, qd, zeros)
    assert taken["sparc"] == pytest.approx(assess_repetition(t, zeros, qd, zeros, fs=50.0)["sparc"], rel=1e-12)
    assert taken["sparc"] != pytest.approx(assess_repetition(t, zeros, qd, zeros, fs=50.7)["sparc"], rel=1e-3)


def test_assess_repetition_of_a_still_limb_and_at_a_slow_rate():
    t = np.arange(0.0, 1.0, 0.01)
    still = np.zeros((t.size, 2))
    out = assess_repetition(t, still, still, still)
    assert math.isnan(out["sparc"]) and math.isnan(out["ldlj"])
    assert out["rom"] == [0.0, 0.0]
    # at 12 Hz the cut-off is held at the Nyquist frequency (6 Hz) instead of 10 Hz
    t = np.arange(0.0, 3.0, 1 / 12)
    speed = min_jerk_speed(t, 1.0, 2.0, 0.5)
    zeros = np.zeros((t.size, 2))
    out = assess_repetition(t, zeros, np.column_stack([speed, 0 * speed]), zeros)
    assert out["sparc"] == pytest.approx(sparc(speed, 12.0, fc=6.0), rel=1e-9)


def test_passive_impedance_with_the_limbs_inertia_recovers_it():
    """Brisk moves: without the inertia term the stiffness is biased, with it K, B, I come back."""
    from rehab_ilc.analysis.assessment import passive_impedance

    t = np.linspace(0.0, 2.0, 2001)
    q = np.stack([0.5 * np.sin(2 * np.pi * 1.5 * t), 0.3 + 0.4 * np.sin(2 * np.pi * 1.1 * t + 0.4)], axis=1)
    qd = np.gradient(q, t, axis=0)
    qdd = np.gradient(qd, t, axis=0)
    K, B, inertia, q0 = np.array([5.0, 4.0]), np.array([0.25, 0.2]), np.array([0.25, 0.05]), np.array([0.0, 0.3])
    tau = -K * (q - q0) - B * qd - inertia * qdd
    fit = passive_impedance(q, qd, tau, rest=q0, qdd=qdd)
    assert np.allclose(fit.stiffness, K, rtol=1e-9) and np.allclose(fit.damping, B, rtol=1e-9)
    assert np.allclose(fit.inertia, inertia, rtol=1e-9)
    biased = passive_impedance(q, qd, tau, rest=q0)
    assert biased.inertia is None and abs(biased.stiffness[0] - K[0]) > 0.2 * K[0]


def test_spasticity_hinge_recovers_the_catch():
    from rehab_ilc.analysis.assessment import spasticity_hinge

    t = np.linspace(0.0, 2.0, 4001)
    qd = np.stack([4.0 * np.sin(2 * np.pi * 0.5 * t), 3.0 * np.sin(2 * np.pi * 0.7 * t)], axis=1)
    gain, vth = np.array([0.8, 0.0]), 2.5
    tau = -gain * np.maximum(np.abs(qd) - vth, 0.0) * np.sign(qd)
    fit = spasticity_hinge(qd, tau, thresholds=np.arange(0.0, 4.0, 0.05))
    assert fit.gain[0] == pytest.approx(0.8, rel=1e-9) and fit.threshold[0] == pytest.approx(2.5)
    assert fit.gain[1] == 0.0 and np.isnan(fit.threshold[1])  # no catch at joint 2
    assert fit.r2[0] == pytest.approx(1.0, abs=1e-12) and np.isnan(fit.r2[1])
    # a weak catch (torques of thousandths of a N m) fits as well
    weak = spasticity_hinge(qd, tau * 1e-3, thresholds=np.arange(0.0, 4.0, 0.05))
    assert weak.gain[0] == pytest.approx(0.8e-3, rel=1e-9) and weak.r2[0] == pytest.approx(1.0, abs=1e-12)
    noisy = tau + np.random.default_rng(3).normal(0.0, 0.05, tau.shape)
    fit = spasticity_hinge(qd, noisy)
    assert fit.gain[0] == pytest.approx(0.8, rel=0.1) and fit.threshold[0] == pytest.approx(2.5, abs=0.2)
    # its R^2 is the noise-limited one, 1 - sigma^2 / var(tau), up to the threshold grid's fit
    assert fit.r2[0] == pytest.approx(1.0 - 0.05**2 / noisy[:, 0].var(), abs=0.01)
    with pytest.raises(ValueError, match="spasticity_hinge: thresholds must be finite and >= 0"):
        spasticity_hinge(qd, tau, thresholds=[-1.0])


def test_assess_repetition_uses_the_documented_smoothness_parameters_end_to_end(rng):
    """The per-repetition SPARC is the authors' ``sparc(speed, fs, padlevel=4, fc=10 Hz,
    amp_th=0.05)`` and LDLJ their ``log_dimensionless_jerk(speed, fs, 'vel')``, on the joint-space
    speed of a reaching movement with a 14 Hz tremor: a component that a cutoff other than 10 Hz
    would count (the test checks that it does), so a changed cutoff cannot pass."""
    ref = pytest.importorskip("monalysa.quality.smoothness")
    fs = 1000.0
    t = np.arange(0.0, 2.0, 1.0 / fs)
    s = t / t[-1]
    reach = 10 * s**3 - 15 * s**4 + 6 * s**5  # minimum-jerk, 0 to 1
    tremor = 0.004 * np.sin(2 * np.pi * 14.0 * t) + 1e-4 * rng.standard_normal(t.size)
    q = np.column_stack([0.8 * reach + tremor, 0.5 * reach - tremor])
    qd = np.gradient(q, 1.0 / fs, axis=0)
    out = assess_repetition(t, q, qd, q, fs=fs)
    speed = np.hypot(qd[:, 0], qd[:, 1])
    assert out["sparc"] == pytest.approx(ref.sparc(speed, fs, 4, 10.0, 0.05)[0], abs=1e-9)
    assert out["ldlj"] == pytest.approx(ref.log_dimensionless_jerk(speed, fs, data_type="vel"), abs=1e-9)
    for fc in (15.0, 20.0, 40.0):  # a higher cutoff counts the tremor: it matters on this movement
        assert abs(ref.sparc(speed, fs, 4, fc, 0.05)[0] - out["sparc"]) > 1e-3, fc

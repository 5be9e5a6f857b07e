"""The IMUs: their ideal readings against MuJoCo's gyro and accelerometer sensors, the fused
angles against the true ones, a gyro offset against what a complementary filter's theory says
it costs, and the configuration's refusals."""

import math

import numpy as np
import pytest

pytest.importorskip("imufusion")

from rehab_ilc.io.config import ConfigError, load_config  # noqa: E402
from rehab_ilc.models.imu import ImuPair, link_readings  # noqa: E402

IDEAL = dict(gyro_noise=0.0, gyro_bias=0.0, gyro_bias_walk=0.0, accel_noise=0.0)


def imu_cfg(**kw):
    """``[imu]`` as the configuration validates it, with ``kw`` set."""
    over = [f"imu.{k}={v}" for k, v in kw.items()]
    return load_config(overrides=["imu.enabled=true", *over]).imu


def test_readings_match_mujoco_sensors(arm, rng):
    """Gyro and accelerometer at a site on each link, in the site's frame, over random states
    and the accelerations MuJoCo's own dynamics give them."""
    mujoco = pytest.importorskip("mujoco")
    from rehab_ilc.testing.oracles import mujoco_model

    mount = (0.3 * arm.lengths[0], 0.7 * arm.lengths[1])
    model, data = mujoco_model(arm, imu_mount=mount)
    for _ in range(200):
        data.qpos[:] = rng.uniform(-np.pi, np.pi, 2)
        data.qvel[:] = rng.uniform(-8, 8, 2)
        data.qfrc_applied[:] = rng.uniform(-20, 20, 2)
        mujoco.mj_forward(model, data)
        gyro, accel = link_readings(data.qpos, data.qvel, data.qacc, arm.lengths, mount, arm.gravity)
        s = data.sensordata
        np.testing.assert_allclose(gyro[0], s[0:3], rtol=0, atol=1e-12)
        np.testing.assert_allclose(accel[0], s[3:6], rtol=0, atol=1e-9)
        np.testing.assert_allclose(gyro[1], s[6:9], rtol=0, atol=1e-12)
        np.testing.assert_allclose(accel[1], s[9:12], rtol=0, atol=1e-9)


@pytest.mark.parametrize("q", [(0.0, 0.0), (0.6, -1.1), (-1.2, 2.4), (2.8, 0.9), (-2.0, -2.5)])
def test_still_imus_give_the_angles_in_every_quadrant(q):
    """At rest the fused angles are the true ones, the forearm's beyond +-90 deg from the
    horizontal and the elbow's wrapped as a joint's (not a turn)."""
    pair = ImuPair(imu_cfg(**IDEAL), (0.5, 0.5), 9.8, 1e-3)
    pair.settle(np.array(q), seconds=3.0)  # Fusion's own start-up time
    np.testing.assert_allclose(pair.out[0:2], q, rtol=0, atol=1e-4)
    np.testing.assert_array_equal(pair.out[2:4], 0.0)


def sinusoid(seconds=3.0, dt=1e-3):
    t = np.arange(0.0, seconds, dt)
    q = np.stack([np.sin(2 * np.pi * t), np.cos(2 * np.pi * t)], axis=1)
    qd = 2 * np.pi * np.stack([np.cos(2 * np.pi * t), -np.sin(2 * np.pi * t)], axis=1)
    qdd = -((2 * np.pi) ** 2) * q
    return q, qd, qdd


def track(pair, q, qd, qdd):
    pair.settle(q[0])
    return np.array([pair.measure(q[i], qd[i], qdd[i]).copy() for i in range(len(q))])


def test_fused_angles_follow_the_paper_exercise():
    """The paper's 1 Hz, 1 rad exercise: the mount points accelerate by up to ~1.6 g, which
    the accelerometer cannot tell from gravity; the fused angles stay within a degree, the
    gyro's rates are the true ones."""
    q, qd, qdd = sinusoid()
    out = track(ImuPair(imu_cfg(**IDEAL), (0.5, 0.5), 9.8, 1e-3), q, qd, qdd)
    err = out[:, 0:2] - q
    assert np.abs(err).max() < math.radians(1.0)
    assert np.sqrt(np.mean(err**2)) > 1e-4  # the dynamic acceleration does cost something
    np.testing.assert_allclose(out[:, 2:4], qd, rtol=0, atol=1e-5)  # float32 inside Fusion's offset


def test_samples_are_held_between_imu_samples():
    q, qd, qdd = sinusoid(1.0)
    out = track(ImuPair(imu_cfg(sample_rate=250, **IDEAL), (0.5, 0.5), 9.8, 1e-3), q, qd, qdd)
    assert np.all(out[1:4] == out[0]) and np.any(out[4] != out[0])  # a new sample every 4 periods
    np.testing.assert_allclose(out[::4, 2:4], qd[::4], rtol=0, atol=1e-5)


@pytest.mark.parametrize("gain", [1.0, 2.0])
def test_a_gyro_offset_costs_offset_over_gain(gain):
    """A complementary filter with accelerometer feedback ``gain`` (1/s) on the cross product of
    the measured and estimated gravity settles a constant gyro offset ``b`` (rad/s) to a tilt
    error of ``asin(b / gain)`` (rad), with time constant 1/gain: the offset and the gain reach
    Fusion in its units (deg/s, and its gain as is). The offset, 5.7 deg/s, is above what
    Fusion's offset estimator takes for still (3 deg/s), so it stays whole."""
    pair = ImuPair(imu_cfg(gain=gain, settle_time=0.5, **IDEAL), (0.5, 0.5), 9.8, 1e-3)
    q = np.array([0.4, 0.3])
    pair.settle(q)
    b = 0.1  # rad/s, on the in-plane axis of the upper arm's unit
    pair.bias[0] = [0.0, 0.0, b]
    zero = np.zeros(2)
    for _ in range(round(8 / gain / 1e-3)):  # 8 time constants
        out = pair.measure(q, zero, zero)
    # a positive offset on the joint axis reads as turning on: the estimate leads by b / gain
    assert out[0] - q[0] == pytest.approx(math.asin(b / gain), rel=0.01)
    assert out[2] == pytest.approx(b, rel=1e-3)  # the rate carries it whole


def test_noise_is_seeded_and_its_size_is_the_datasheets():
    """The default (datasheet) noise at rest: the angle's spread is far below the gyro's
    white noise integrated, and two pairs with one seed agree sample for sample."""
    cfg = imu_cfg()
    q = np.array([0.2, 0.5])
    zero = np.zeros(2)
    runs = []
    for seed in (0, 0, 1):
        pair = ImuPair(cfg.model_copy(update={"seed": seed}), (0.5, 0.5), 9.8, 1e-3)
        pair.settle(q)
        runs.append(np.array([pair.measure(q, zero, zero).copy() for _ in range(2000)]))
    np.testing.assert_array_equal(runs[0], runs[1])
    assert np.any(runs[0] != runs[2])
    rate_std = runs[0][:, 2].std()
    assert rate_std == pytest.approx(cfg.gyro_noise * math.sqrt(cfg.sample_rate), rel=0.1)
    assert np.abs(runs[0][:, 0:2] - q).max() < math.radians(0.5)


@pytest.mark.parametrize(
    "override, message",
    [
        ("imu.sample_rate=300", "imu.sample_rate: must divide the control rate 1 / simulation.dt = 1000 Hz"),
        ("imu.sample_rate=2000", "imu.sample_rate: must divide the control rate"),
        ("imu.mount=[0.2,0.6]", "imu.mount: unit 2 must sit on its link, at most arm.lengths[1] = 0.5 m"),
        ("noise.position_quantum=1e-4", "noise.position_quantum: must be 0 with imu.enabled = true"),
        ("imu.gain=0", "imu.gain"),
    ],
)
def test_config_refuses_what_cannot_be_sampled_or_mounted(override, message):
    with pytest.raises(ConfigError, match=message.replace("[", r"\[").replace("(", r"\(")):
        load_config(overrides=["imu.enabled=true", "simulation.dt=1e-3", override])


def test_simulate_and_batches_refuse_imu_angles_naming_the_loop():
    from rehab_ilc.simulation.batch import simulate_batch
    from rehab_ilc.simulation.session import simulate

    cfg = load_config(preset="robust", overrides=["imu.enabled=true", *ENCODERS_OFF])
    with pytest.raises(ConfigError, match=r"imu.enabled: .*simulate_loop\(cfg\)"):
        simulate(cfg)
    with pytest.raises(ConfigError, match=r"imu.enabled: .*simulate_loop\(cfg\)"):
        simulate_batch(cfg, vary={"noise.seed": [1, 2]})


ENCODERS_OFF = [f"noise.{k}=0" for k in ("position_std", "position_quantum", "velocity_std", "velocity_quantum")]

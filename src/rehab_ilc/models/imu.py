"""Joint angles from two IMUs, as the paper's rig measures them.

One inertial measurement unit is strapped to each link, at ``mount`` (m) from the link's own
joint: the upper arm's at ``r1`` along link 1, the forearm's at ``r2`` along link 2. Each has a
3-axis gyroscope and a 3-axis accelerometer. What they read (:func:`link_readings`), in the
link's frame (x along the link, y its normal in the arm's plane, z the joint axis), is what
MuJoCo's ``gyro`` and ``accelerometer`` sensors read at a site there:

    gyro_1 = (0, 0, q1'),               gyro_2 = (0, 0, q1' + q2')
    accel_i = R_i^T (a_i - g)            (the specific force, m/s^2; g = (0, -g, 0))

with ``a_i`` the mount point's acceleration from the joint angles, rates and accelerations.

:class:`ImuPair` adds what a MEMS IMU adds (white noise on every axis, a turn-on gyro bias
that then walks), samples at ``imu.sample_rate`` and hands each unit's readings to the
x-io Fusion AHRS (the ``imufusion`` package: its gyro bias estimator and its complementary
filter with acceleration rejection; nothing of the fusion is written here). The link's
absolute angle is read from the fused orientation's gravity direction (yaw-free, so the
unobservable heading of a magnetometer-less IMU does not enter), and

    q1 = theta_1,   q2 = theta_2 - theta_1,   q1' = w_1,   q2' = w_2 - w_1

with ``w_i`` the gyros' in-plane rates less Fusion's bias estimate. Between samples the
angles are held. ``imufusion`` is an optional dependency (``pip install ".[imu]"``),
imported when an :class:`ImuPair` is built.
"""

from __future__ import annotations

import math

import numpy as np

DEG = 180.0 / math.pi
G0 = 9.80665  # m/s^2 per g: the unit Fusion takes accelerations in


def link_readings(q, qd, qdd, lengths, mount, gravity: float) -> tuple[np.ndarray, np.ndarray]:
    """The ideal readings of an IMU on each link, in the link's frame (no noise, no bias).

    Parameters
    ----------
    q, qd, qdd : array_like
        (2,) joint angles (rad), rates (rad/s) and accelerations (rad/s^2).
    lengths : sequence of float
        (l1, l2) link lengths (m); l1 places the elbow.
    mount : sequence of float
        (r1, r2) each IMU's distance from its link's joint (m).
    gravity : float
        g (m/s^2), along -y.

    Returns
    -------
    gyro : numpy.ndarray
        (2, 3) angular rate of each unit (rad/s), in its link's frame.
    accel : numpy.ndarray
        (2, 3) specific force of each unit (m/s^2), in its link's frame: +g along the link's
        normal when the link lies horizontal and still.
    """
    q1, q2 = float(q[0]), float(q[1])
    w1, w12 = float(qd[0]), float(qd[0]) + float(qd[1])
    a1, a12 = float(qdd[0]), float(qdd[0]) + float(qdd[1])
    t12 = q1 + q2
    c1, s1, c12, s12 = math.cos(q1), math.sin(q1), math.cos(t12), math.sin(t12)
    r1, r2 = float(mount[0]), float(mount[1])
    l1 = float(lengths[0])
    # world accelerations of the mount points (tangential + centripetal), minus gravity
    p1 = (r1 * (-a1 * s1 - w1 * w1 * c1), r1 * (a1 * c1 - w1 * w1 * s1) + gravity)
    elbow = (l1 * (-a1 * s1 - w1 * w1 * c1), l1 * (a1 * c1 - w1 * w1 * s1))
    p2 = (
        elbow[0] + r2 * (-a12 * s12 - w12 * w12 * c12),
        elbow[1] + r2 * (a12 * c12 - w12 * w12 * s12) + gravity,
    )
    gyro = np.array([[0.0, 0.0, w1], [0.0, 0.0, w12]])
    accel = np.array(
        [
            [c1 * p1[0] + s1 * p1[1], -s1 * p1[0] + c1 * p1[1], 0.0],
            [c12 * p2[0] + s12 * p2[1], -s12 * p2[0] + c12 * p2[1], 0.0],
        ]
    )
    return gyro, accel


def _to_sensor(v: np.ndarray) -> np.ndarray:
    """Link frame (x along, y normal, z joint axis) to the IMU's own axes as it is strapped
    on: x along the link, z the link's normal (up when the link is horizontal, as Fusion's
    NWU convention has a level IMU), y = -(joint axis), so the frame stays right-handed."""
    return np.array([v[0], -v[2], v[1]])


def _link_angle(quaternion: np.ndarray) -> float:
    """The link's angle from the horizontal (rad) from a fused orientation: atan2 of the
    earth-up components of the IMU's x and z axes (independent of the heading)."""
    w, x, y, z = (float(v) for v in quaternion)
    up_of_x = 2.0 * (x * z - w * y)  # R[2, 0]
    up_of_z = 1.0 - 2.0 * (x * x + y * y)  # R[2, 2]
    return math.atan2(up_of_x, up_of_z)


class ImuPair:
    """The two IMUs and their fusion, one control period at a time.

    Parameters
    ----------
    imu : ImuConfig
        ``[imu]``: the units' rate, mounting, noise, bias and Fusion's settings (SI units).
    lengths : sequence of float
        (l1, l2) the arm's link lengths (m).
    gravity : float
        g (m/s^2).
    dt : float
        The control period (s); ``imu.sample_rate`` divides ``1 / dt``.
    """

    def __init__(self, imu, lengths, gravity: float, dt: float):
        import imufusion

        self.cfg = imu
        self.lengths = tuple(float(v) for v in lengths)
        self.mount = tuple(float(v) for v in imu.mount)
        self.gravity = float(gravity)
        self.rate = float(imu.sample_rate)
        self.every = max(1, round(1.0 / (self.rate * dt)))  # control periods per IMU sample
        self.rng = np.random.default_rng(imu.seed)
        fs = self.rate
        self.gyro_std = imu.gyro_noise * math.sqrt(fs)  # rad/s per sample
        self.accel_std = imu.accel_noise * math.sqrt(fs)  # m/s^2 per sample
        self.walk_std = imu.gyro_bias_walk / math.sqrt(fs)  # rad/s per sample
        self.bias = self.rng.normal(0.0, imu.gyro_bias, size=(2, 3)) if imu.gyro_bias > 0 else np.zeros((2, 3))
        self.ahrs = [imufusion.Ahrs() for _ in range(2)]
        self.offset = [imufusion.Bias() for _ in range(2)]
        for ahrs, offset in zip(self.ahrs, self.offset, strict=True):
            ahrs.set_settings(
                imufusion.AhrsSettings(
                    sample_rate=fs,
                    convention=imufusion.CONVENTION_NWU,
                    gain=imu.gain,
                    gyroscope_range=2000.0,  # deg/s: a MEMS gyro's widest range, far above any arm
                    acceleration_rejection=imu.acceleration_rejection * DEG,
                    magnetic_rejection=0.0,
                    rejection_timeout=round(5 * fs),  # samples: Fusion's own default of 5 s
                )
            )
            ahrs.set_sample_period(1.0 / fs)
            offset.set_settings(imufusion.BiasSettings(sample_rate=fs))
        self.out = np.zeros(4)  # q (2, rad), q' (2, rad/s): what the last sample gave
        self.count = 0  # control periods since the last sample

    def _sample(self, q, qd, qdd) -> None:
        gyro, accel = link_readings(q, qd, qdd, self.lengths, self.mount, self.gravity)
        theta = np.empty(2)
        rate = np.empty(2)
        for i in range(2):
            self.bias[i] += self.rng.normal(0.0, self.walk_std, size=3) if self.walk_std > 0 else 0.0
            g = gyro[i] + self.bias[i] + (self.rng.normal(0.0, self.gyro_std, size=3) if self.gyro_std > 0 else 0.0)
            a = accel[i] + (self.rng.normal(0.0, self.accel_std, size=3) if self.accel_std > 0 else 0.0)
            g_s = _to_sensor(g) * DEG  # Fusion: deg/s and g
            g_s = self.offset[i].update(g_s)  # its bias estimate removed (learned while still)
            self.ahrs[i].update_no_magnetometer(g_s, _to_sensor(a) / G0)
            theta[i] = _link_angle(self.ahrs[i].get_quaternion())
            rate[i] = -g_s[1] / DEG  # the in-plane rate is about the IMU's -y
        # theta_2 - theta_1 wrapped to (-pi, pi]: the elbow's angle, not a turn of it
        self.out[0] = theta[0]
        self.out[1] = math.remainder(theta[1] - theta[0], 2.0 * math.pi)
        self.out[2] = rate[0]
        self.out[3] = rate[1] - rate[0]

    def settle(self, q, seconds: float | None = None) -> None:
        """The units at rest at the joint angles ``q`` (rad) for ``seconds`` (default
        ``imu.settle_time``): Fusion restarted and run there with its start-up gain, then
        switched to its own gain (its bias estimator learns while still). What a session's
        IMUs do before its first sample, and after the simulation puts the arm back at its
        start posture.

        Parameters
        ----------
        q : array_like
            (2,) the joint angles they rest at (rad).
        seconds : float, optional
            How long they rest (s).
        """
        for ahrs in self.ahrs:
            ahrs.restart()
        zero = np.zeros(2)
        n = round((self.cfg.settle_time if seconds is None else seconds) * self.rate)
        for _ in range(max(1, n)):
            self._sample(q, zero, zero)
        for ahrs in self.ahrs:  # settled: from here on Fusion's own gain, not its start-up's (10)
            ahrs.skip_startup()
        self.count = 0

    def measure(self, q, qd, qdd) -> np.ndarray:
        """The joint angles and rates the IMUs give this control period (a new sample every
        ``1 / (sample_rate dt)`` periods, held between).

        Parameters
        ----------
        q, qd, qdd : array_like
            (2,) the true joint angles (rad), rates (rad/s) and accelerations (rad/s^2).

        Returns
        -------
        numpy.ndarray
            (4,) q (rad) and q' (rad/s) as measured (a view of this object's output: copy it
            to keep it).
        """
        if self.count == 0:
            self._sample(q, qd, qdd)
        self.count = (self.count + 1) % self.every
        return self.out

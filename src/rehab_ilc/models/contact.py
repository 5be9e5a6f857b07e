"""The cuff and the force sensor.

The cuff is a spring-damper between the robot's end-effector ``p_r`` and the patient's limb
point ``p_h`` (both from the kinematics of their chains):

    F = K_c (p_h - p_r) + B_c (p_h' - p_r')        (N, force of the cuff on the robot)

It acts on the robot as ``J_r^T F`` and on the limb as ``-J_h^T F``.

The patient's upper arm also rests in a strap on the robot's first link: a rotational
spring-damper ``tau_s = K_s (q_h1 - q1) + B_s (q_h1' - q1')`` on joint 1 (``+tau_s`` on the
robot, ``-tau_s`` on the limb). Without it the coupling would be ill-posed: the paper's
trajectory stretches the arm straight (q2 = cos 2 pi t crosses 0), where an endpoint-only
coupling no longer fixes the limb's elbow and the limb can fold the other way. The strap
torque is not measured (the sensor sits at the end-effector).

The 3-axis force sensor
between cuff and end-effector measures F in the plane (x, y) with an offset, Gaussian noise
and a first-order low-pass (its anti-aliasing filter), sampled once per control period.
"""

from __future__ import annotations

import math

from ..numerics.jit import leaf

# Indices into the coupling vector.
C_K, C_B, C_KS, C_BS = range(4)


@leaf
def cuff_force(cuff, pr0, pr1, vr0, vr1, ph0, ph1, vh0, vh1):
    """Cuff force on the robot (N) from the end-effector ``pr``, ``vr`` and the limb point ``ph``, ``vh``.

    Parameters
    ----------
    cuff : numpy.ndarray or tuple of float
        (4,) coupling vector ``[K_c (N/m), B_c (N s/m), K_s (N m/rad), B_s (N m s/rad)]``;
        the cuff's stiffness ``C_K`` and damping ``C_B`` are read.
    pr0, pr1 : float
        The robot's end-effector position p_r (m).
    vr0, vr1 : float
        Its velocity p_r' (m/s).
    ph0, ph1 : float
        The limb's cuff point p_h (m).
    vh0, vh1 : float
        Its velocity p_h' (m/s).

    Returns
    -------
    tuple of float
        ``F = K_c (p_h - p_r) + B_c (p_h' - p_r')`` (N), x and y.
    """
    return cuff[C_K] * (ph0 - pr0) + cuff[C_B] * (vh0 - vr0), cuff[C_K] * (ph1 - pr1) + cuff[C_B] * (vh1 - vr1)


@leaf
def cuff_force_into(cuff, p_r, v_r, p_h, v_h, out):
    """Cuff force on the robot (N), into ``out`` (2,).

    Parameters
    ----------
    cuff : numpy.ndarray or tuple of float
        (4,) coupling vector ``[K_c (N/m), B_c (N s/m), K_s (N m/rad), B_s (N m s/rad)]``;
        the cuff's stiffness ``C_K`` and damping ``C_B`` are read.
    p_r : numpy.ndarray
        (2,) the robot's end-effector position (m).
    v_r : numpy.ndarray
        (2,) its velocity (m/s).
    p_h : numpy.ndarray
        (2,) the limb's cuff point (m).
    v_h : numpy.ndarray
        (2,) its velocity (m/s).
    out : numpy.ndarray
        (2,) output: receives the force of :func:`cuff_force` (N).
    """
    out[0], out[1] = cuff_force(cuff, p_r[0], p_r[1], v_r[0], v_r[1], p_h[0], p_h[1], v_h[0], v_h[1])


def lowpass_coefficient(cutoff_hz, dt: float) -> float:
    """``a`` of ``y_i = a y_{i-1} + (1 - a) x_i`` for a first-order low-pass.

    Parameters
    ----------
    cutoff_hz : float or None
        The cut-off frequency (Hz); 0 or None is no filter.
    dt : float
        The sampling period (s).

    Returns
    -------
    float
        ``a = exp(-2 pi cutoff_hz dt)``, or 0 (no filter) for a cut-off of 0 or None.
    """
    if cutoff_hz is None or cutoff_hz == 0:
        return 0.0
    return math.exp(-2.0 * math.pi * cutoff_hz * dt)

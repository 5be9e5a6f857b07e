"""The cuff and the force sensor.

The cuff is a spring-damper between the robot's end-effector ``p_r`` and the patient's limb
point ``p_h`` (both from the kinematics of their chains):

    F = K_c (p_h - p_r) + B_c (p_h' - p_r')        (N, force of the cuff on the robot)

It acts on the robot as ``J_r^T F`` and on the limb as ``-J_h^T F``. The 3-axis force sensor
between cuff and end-effector measures F in the plane (x, y) with an offset, Gaussian noise
and a first-order low-pass (its anti-aliasing filter), sampled once per control period.
"""

from __future__ import annotations

import math

from numba import njit

# Indices into the cuff vector.
C_K, C_B = range(2)


@njit(cache=True)
def cuff_force_into(cuff, p_r, v_r, p_h, v_h, out):
    """Cuff force on the robot (N), into ``out`` (2,)."""
    for a in range(2):
        out[a] = cuff[C_K] * (p_h[a] - p_r[a]) + cuff[C_B] * (v_h[a] - v_r[a])


def lowpass_coefficient(cutoff_hz, dt: float) -> float:
    """``a`` of ``y_i = a y_{i-1} + (1 - a) x_i`` for a first-order low-pass; 0 = no filter."""
    if cutoff_hz is None:
        return 0.0
    return math.exp(-2.0 * math.pi * cutoff_hz * dt)

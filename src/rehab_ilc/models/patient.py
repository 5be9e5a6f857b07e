"""The patient's impaired limb, held by the robot through a cuff at the end-effector.

The limb is a second 2-link chain on the robot's base (shoulder on joint 1, elbow on
joint 2), with its own segment inertia (the arm kernels of :mod:`rehab_ilc.models.arm` over a
patient parameter vector) and a joint-space impedance of its own:

    M_h(q_h) q_h'' + C_h q_h' + G_h = tau_h - J_h^T F
    tau_h = -K (q_h - q_rest) - B q_h' - tau_spas(q_h') + tau_vol(t)

``F`` is the cuff force on the robot (so ``-F`` acts on the limb). ``K``, ``B`` are the
passive joint stiffness and damping (relaxed elbow 0.4-1.8 N m/rad, active up to about
25 N m/rad; damping about 0.05 K unless given). The spasticity term is a velocity-dependent
resistance that rises above a stretch-velocity threshold ``v_th``:
``tau_spas = k_s (|q_h'| - v_th) sgn(q_h')`` for ``|q_h'| > v_th``, zero below (the
velocity-dependent catch of a spastic muscle, Lance 1980). ``tau_vol`` is the patient's own
voluntary torque profile (it fights back), given per sample.

Between trials the stiffness (and with it the default damping) changes by a configured
fraction: the "time-varying environment" of the paper.
"""

from __future__ import annotations

import math

import numpy as np

from ..numerics.jit import leaf

# Indices into the patient impedance vector.
K1, K2, B1, B2, QR1, QR2, KS, VTH = range(8)
N_PATIENT_PARAMS = 8


@leaf
def _joint_torque(pp, j, qh, qdh, tau_vol):
    t = -pp[K1 + j] * (qh - pp[QR1 + j]) - pp[B1 + j] * qdh + tau_vol
    v = abs(qdh)
    if v > pp[VTH]:
        t -= pp[KS] * (v - pp[VTH]) * (1.0 if qdh > 0 else -1.0)
    return t


@leaf
def patient_torque(pp, qh0, qh1, qdh0, qdh1, vol0, vol1):
    """tau_h of the patient's own joints (N m), without the cuff force, as a pair.

    Parameters
    ----------
    pp : numpy.ndarray or tuple of float
        (N_PATIENT_PARAMS,) patient impedance vector ``[K1, K2, B1, B2, q_rest1, q_rest2, k_s,
        v_th]``: stiffness (N m/rad), damping (N m s/rad), rest posture (rad), spasticity gain
        (N m s/rad) and threshold (rad/s).
    qh0, qh1 : float
        The limb's joint angles q_h (rad).
    qdh0, qdh1 : float
        The limb's joint velocities q_h' (rad/s).
    vol0, vol1 : float
        The patient's voluntary torque tau_vol at this instant (N m).

    Returns
    -------
    tuple of float
        ``tau_h = -K (q_h - q_rest) - B q_h' - tau_spas(q_h') + tau_vol`` per joint (N m).
    """
    return _joint_torque(pp, 0, qh0, qdh0, vol0), _joint_torque(pp, 1, qh1, qdh1, vol1)


@leaf
def patient_torque_into(pp, qh, qdh, tau_vol, out):
    """tau_h of the patient's own joints (N m), without the cuff force, into ``out``.

    Parameters
    ----------
    pp : numpy.ndarray or tuple of float
        (N_PATIENT_PARAMS,) patient impedance vector ``[K1, K2, B1, B2, q_rest1, q_rest2, k_s,
        v_th]``: stiffness (N m/rad), damping (N m s/rad), rest posture (rad), spasticity gain
        (N m s/rad) and threshold (rad/s).
    qh : numpy.ndarray
        (2,) the limb's joint angles (rad).
    qdh : numpy.ndarray
        (2,) the limb's joint velocities (rad/s).
    tau_vol : numpy.ndarray
        (2,) the patient's voluntary torque (N m).
    out : numpy.ndarray
        (2,) output: receives tau_h (N m).
    """
    out[0], out[1] = patient_torque(pp, qh[0], qh[1], qdh[0], qdh[1], tau_vol[0], tau_vol[1])


def stiffness_multipliers(mode: str, fraction: float, trials: int, rng) -> np.ndarray:
    """Per-trial stiffness factors (trial 1 is always 1).

    Parameters
    ----------
    mode : str
        ``"jump"``: every trial independently ``1 + fraction * U(-1, 1)``;
        ``"drift"``: a random walk with steps ``fraction/3 * N(0, 1)`` kept in ``[1 - fraction, 1 + fraction]``;
        ``"none"``: constant.
    fraction : float
        The relative size of the change (``patient.variation_fraction``, in [0, 1)); 0 is constant.
    trials : int
        The number of trials.
    rng : numpy.random.Generator
        The stream the changes are drawn from.

    Returns
    -------
    numpy.ndarray
        (trials,) stiffness factors, the first 1.
    """
    out = np.ones(trials)
    if mode == "none" or fraction == 0:
        return out
    for k in range(1, trials):
        if mode == "jump":
            out[k] = 1.0 + fraction * rng.uniform(-1.0, 1.0)
        else:
            out[k] = min(1.0 + fraction, max(1.0 - fraction, out[k - 1] + fraction / 3.0 * rng.standard_normal()))
    return out


def voluntary_torque(cfg, t) -> np.ndarray:
    """tau_vol(t_i) (N+1, 2): ``amplitude sin(2 pi f t + phase)`` plus an optional pulse.

    Parameters
    ----------
    cfg : PatientConfig
        The ``[patient]`` section: ``voluntary_amplitude`` (N m), ``voluntary_frequency`` (Hz),
        ``voluntary_phase`` (rad), and the pulse ``pulse_torque`` (N m) from ``pulse_start``
        for ``pulse_duration`` (s; 0 is no pulse).
    t : numpy.ndarray
        (N+1,) time grid (s).

    Returns
    -------
    numpy.ndarray
        (N+1, 2) the voluntary torque per joint (N m).
    """
    arg = 2 * math.pi * cfg.voluntary_frequency * t[:, None] + np.asarray(cfg.voluntary_phase)[None, :]
    tau = np.asarray(cfg.voluntary_amplitude)[None, :] * np.sin(arg)
    if cfg.pulse_duration > 0:
        tol = 1e-9  # the grid i dt is not exact in binary
        on = (t >= cfg.pulse_start - tol) & (t < cfg.pulse_start + cfg.pulse_duration - tol)
        tau = tau + on[:, None] * np.asarray(cfg.pulse_torque)[None, :]
    return tau

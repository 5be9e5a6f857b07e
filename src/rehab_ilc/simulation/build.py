"""From a validated configuration to the compiled kernels' frozen parameters: the controller's
(:func:`controller_params`), the plant's (:func:`plant_params`, with the patient's
:func:`patient_params`), the sensors' (:func:`sensor_params`), and the exercise's inputs
(desired force, disturbances). Every path builds its kernels' parameters here: the simulated
session and batch, the real-time loop, the rig and the studies.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from typing import TYPE_CHECKING

import numpy as np

from ..control.laws import KIND_CODES, REGRESSORS, SWITCH_CODES, ControllerParams, n_theta
from ..core.plant import Plant, Sensors
from ..models.actuator import ACTUATOR_CODES, MUSCLE_CODES, N_ACTUATOR_PARAMS, tondu_lopez_gain
from ..models.arm import TwoLinkArm, dynamic_constants
from ..models.contact import lowpass_coefficient
from ..models.patient import N_PATIENT_PARAMS
from .kernel import colored_noise_into

if TYPE_CHECKING:
    from ..io.config import Config
    from ..trajectories import Trajectory


def closed(traj: Trajectory) -> bool:
    """Whether the exercise ends as it starts (position and velocity, to 1e-9): a trial is then
    one period of a periodic motion.

    Parameters
    ----------
    traj : Trajectory
        The exercise's desired trajectory on its time grid.

    Returns
    -------
    bool
        True when q_d and q_d' at the last sample equal those at the first (to 1e-9).
    """
    return bool(np.allclose(traj.q[0], traj.q[-1], atol=1e-9) and np.allclose(traj.qd[0], traj.qd[-1], atol=1e-9))


def q_filter_edges(cfg: Config, traj: Trajectory) -> str:
    """The Q-filter's edge handling for this exercise: ``controller.q_filter_edges``, where
    ``"auto"`` is ``"periodic"`` for a :func:`closed` exercise and ``"gust"`` otherwise.

    Parameters
    ----------
    cfg : Config
        The validated configuration.
    traj : Trajectory
        The exercise's desired trajectory.

    Returns
    -------
    str
        The edge handling, ``controller.q_filter_edges`` with ``"auto"`` resolved.
    """
    edges = cfg.controller.q_filter_edges
    if edges == "auto":
        return "periodic" if closed(traj) else "gust"
    return edges


def float_tuple(values: Iterable[float]) -> tuple[float, ...]:
    """A homogeneous tuple of floats: what the compiled laws take for small vectors (no
    reference counting in the hot path, unlike arrays).

    Parameters
    ----------
    values : iterable of float
        The vector's entries (an array, a list, ...).

    Returns
    -------
    tuple of float
        The entries as Python floats, in order.
    """
    return tuple(float(v) for v in values)


def controller_params(cfg: Config) -> ControllerParams:
    """The compiled law's parameters from a validated config.

    Parameters
    ----------
    cfg : Config
        The validated configuration.

    Returns
    -------
    ControllerParams
        The law's frozen parameters: gains, Gamma, switching, projection bounds, the impedance
        M_d, C_d, S_d and the force limits (N).
    """
    c = cfg.controller
    m = n_theta(c.regressor)
    bound = c.theta_bound_vector(m)
    return ControllerParams(
        kind=KIND_CODES[c.kind],
        kp=float_tuple(c.kp),
        ki=float_tuple(c.ki),
        kd=float_tuple(c.kd),
        gamma=float_tuple(c.gamma_matrix(m).ravel()),
        gamma_diagonal=bool(np.count_nonzero(c.gamma_matrix(m) - np.diag(np.diag(c.gamma_matrix(m)))) == 0),
        switching=SWITCH_CODES[c.switching],
        eps=float(c.eps),
        forgetting=float(c.forgetting),
        project=bool(c.projection),
        theta_min=float_tuple(-bound),
        theta_max=float_tuple(bound),
        regressor=REGRESSORS[c.regressor][0],
        m_d=float_tuple(cfg.impedance.m_d),
        c_d=float_tuple(cfg.impedance.c_d),
        s_d=float_tuple(cfg.impedance.s_d),
        lengths=float_tuple(cfg.arm.lengths),
        force_feedforward=bool(cfg.impedance.force_feedforward),
        f_yield=float(cfg.safety.yield_fraction * cfg.safety.max_contact_force) if cfg.patient.enabled else math.inf,
        f_max=float(cfg.safety.max_contact_force),
        yield_scale=float(cfg.safety.yield_scale),
        update_in_trial=c.theta_update == "in_trial",
        regressor_on_reference=c.regressor_state == "reference",
        laws=tuple(KIND_CODES.values()),
    )


def patient_params(cfg: Config, stiffness_factor: float = 1.0) -> np.ndarray:
    """The patient impedance vector for one trial (stiffness scaled by this trial's factor).

    Parameters
    ----------
    cfg : Config
        The validated configuration.
    stiffness_factor : float, optional
        This trial's multiplier of the configured stiffness (and damping; with no damping
        configured, the damping is 0.05 times the scaled stiffness).

    Returns
    -------
    numpy.ndarray
        (N_PATIENT_PARAMS,) stiffness (N m/rad), damping (N m s/rad), rest posture (rad),
        spasticity gain and threshold.
    """
    pc = cfg.patient
    k = np.asarray(pc.stiffness, float) * stiffness_factor
    b = 0.05 * k if pc.damping is None else np.asarray(pc.damping, float) * stiffness_factor
    pp = np.zeros(N_PATIENT_PARAMS)
    pp[0:2], pp[2:4], pp[4:6] = k, b, pc.rest_posture
    pp[6], pp[7] = pc.spasticity_gain, pc.spasticity_threshold
    return pp


def plant_params(cfg: Config) -> Plant:
    """The compiled plant's parameters from a validated config (the patient at trial 1's stiffness).

    Parameters
    ----------
    cfg : Config
        The validated configuration.

    Returns
    -------
    Plant
        The arm's and the limb's parameters, the patient, cuff and actuator parameters, the
        valves' dead time in control periods, and the dynamic constants.
    """
    a = cfg.actuator
    pa = np.zeros(N_ACTUATOR_PARAMS)
    lead = a.lag / a.compensation_filter if a.lag_compensation else 0.0
    pa[:] = [
        MUSCLE_CODES[a.muscle],
        *a.moment_arm,
        *a.muscles_per_side,
        a.contraction,
        a.contraction_per_rad,
        *a.mid_posture,
        a.max_contraction,
        a.max_pressure,
        a.lag,
        lead,
        math.exp(-cfg.simulation.dt / a.compensation_filter),
        float(a.antagonist == "precharge"),
    ]
    limb = TwoLinkArm(
        masses=cfg.patient.masses,
        lengths=cfg.arm.lengths,
        com=cfg.patient.com,
        inertias=cfg.patient.inertias,
        gravity=cfg.patient.gravity,
    )
    arm_p, limb_p = float_tuple(cfg.arm_model().params), float_tuple(limb.params)
    return Plant(
        arm=arm_p,
        limb=limb_p,
        patient=float_tuple(patient_params(cfg)),
        cuff=float_tuple(
            [cfg.contact.stiffness, cfg.contact.damping, cfg.contact.strap_stiffness, cfg.contact.strap_damping]
        ),
        has_patient=bool(cfg.patient.enabled),
        actuator=ACTUATOR_CODES[a.kind],
        pam=float_tuple(pa),
        tl_gain=float(tondu_lopez_gain(a.max_contraction)),
        dead_steps=int(round(a.dead_time / cfg.simulation.dt)) if a.kind == "pam" else 0,
        arm_dyn=dynamic_constants(arm_p),
        limb_dyn=dynamic_constants(limb_p),
    )


def sensor_key(cfg: Config) -> tuple:
    """What :func:`sensor_params` reads of ``cfg`` (its setup-cache key: not the whole noise
    section, whose seed differs from member to member of a batch).

    Parameters
    ----------
    cfg : Config
        The validated configuration.

    Returns
    -------
    tuple
        ``(position_quantum, velocity_quantum, sensor_offset, sensor_cutoff, dt)``.
    """
    nz, c = cfg.noise, cfg.contact
    return (
        float(nz.position_quantum),
        float(nz.velocity_quantum),
        tuple(c.sensor_offset),
        c.sensor_cutoff,
        cfg.simulation.dt,
    )


def sensor_params(cfg: Config) -> Sensors:
    """The compiled sensors' parameters from a validated config.

    Parameters
    ----------
    cfg : Config
        The validated configuration.

    Returns
    -------
    Sensors
        The position (rad) and velocity (rad/s) quanta, the force sensor's offset (N) and its
        low-pass coefficient.
    """
    return Sensors(
        quantum_q=float(cfg.noise.position_quantum),
        quantum_qd=float(cfg.noise.velocity_quantum),
        force_offset=float_tuple(cfg.contact.sensor_offset),
        force_alpha=float(lowpass_coefficient(cfg.contact.sensor_cutoff, cfg.simulation.dt)),
    )


def desired_force(cfg: Config, t: np.ndarray) -> np.ndarray:
    """The desired contact force F_d(t_i), task space: ``offset + amplitude sin(2 pi f t + phase)``.

    Parameters
    ----------
    cfg : Config
        The validated configuration.
    t : numpy.ndarray
        (N+1,) time grid (s).

    Returns
    -------
    numpy.ndarray
        (N+1, 2) F_d along x and y (N).
    """
    im = cfg.impedance
    arg = 2 * math.pi * im.f_d_frequency * t[:, None] + np.asarray(im.f_d_phase)[None, :]
    return np.asarray(im.f_d_offset)[None, :] + np.asarray(im.f_d_amplitude)[None, :] * np.sin(arg)


def repeating_disturbance(cfg: Config, t: np.ndarray) -> np.ndarray:
    """The repeating disturbance torque tau_d(t_i): ``offset + amplitude sin(2 pi f t + phase)`` per joint.

    Parameters
    ----------
    cfg : Config
        The validated configuration.
    t : numpy.ndarray
        (N+1,) time grid (s).

    Returns
    -------
    numpy.ndarray
        (N+1, 2) tau_d per joint (N m).
    """
    d = cfg.disturbance
    arg = 2 * math.pi * d.repeating_frequency * t[:, None] + np.asarray(d.repeating_phase)[None, :]
    return np.asarray(d.repeating_offset)[None, :] + np.asarray(d.repeating_amplitude)[None, :] * np.sin(arg)


def nonrepeating_pole(cfg: Config, dt: float) -> float:
    """The pole of the non-repeating disturbance's first-order low-pass.

    Parameters
    ----------
    cfg : Config
        The validated configuration.
    dt : float
        The sampling period (s).

    Returns
    -------
    float
        ``exp(-2 pi f_c dt)`` for ``disturbance.nonrepeating_cutoff`` f_c (Hz); -1 (white
        noise) when no cutoff is set.
    """
    d = cfg.disturbance
    if d.nonrepeating_cutoff is None:
        return -1.0
    return math.exp(-2 * math.pi * d.nonrepeating_cutoff * dt)


def nonrepeating_disturbance(cfg: Config, n: int, dt: float, rng: np.random.Generator) -> np.ndarray:
    """The trial's non-repeating disturbance torque: white noise low-passed to
    ``disturbance.nonrepeating_cutoff`` at unit variance, times the configured standard
    deviation of each joint (:func:`~rehab_ilc.simulation.kernel.colored_noise_into`, the batch
    kernel's own).

    Parameters
    ----------
    cfg : Config
        The validated configuration.
    n : int
        The number of samples.
    dt : float
        The sampling period (s).
    rng : numpy.random.Generator
        The generator the white noise is drawn from (nothing is drawn when every standard
        deviation is zero).

    Returns
    -------
    numpy.ndarray
        (n, 2) disturbance torque per joint (N m); zeros when every standard deviation is zero.
    """
    std = np.asarray(cfg.disturbance.nonrepeating_std, dtype=float)
    if not np.any(std > 0):
        return np.zeros((n, 2))
    w = rng.standard_normal((n, 2))
    colored_noise_into(w, nonrepeating_pole(cfg, dt), std[0], std[1])
    return w

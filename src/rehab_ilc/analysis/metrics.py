"""Per-trial metrics from the true simulated signals (never the noisy measurements).

* ``rms_error``, ``max_error``: RMS and peak of ``e = q_d - q`` per joint over all N+1
  samples (rad).
* ``rms_velocity_error``: RMS of ``e' = q_d' - q'`` per joint (rad/s).
* ``energy``: the composite energy of eq. 6-7 at the end of the trial,
  ``W_k = V_k(T) + 1/2 int_0^T theta~_k^T Gamma^{-1} theta~_k dt`` with
  ``V_k = 1/2 e'^T M(q) e' + 1/2 e^T K_P e``. Eq. 7 writes ``M_d``; for motion control the
  inertia that the proof of Tayebi (2004) uses is the arm's ``M(q)``, taken here. The true
  parameter ``theta(t)`` is not unique for a regressor with more columns than joints; we take
  the one the learning law converges to: the minimum ``Gamma^{-1}``-norm solution of
  ``phi_d theta = tau*`` along the desired motion, ``theta_ref = Gamma phi_d^T (phi_d Gamma phi_d^T)^+ tau*``,
  with ``tau* = M(q_d) q_d'' + C(q_d, q_d') q_d' + G(q_d) + tau_d,rep`` the torque that realises
  the desired motion and ``phi_d = [psi(q_d, q_d'), 0]`` (``sgn(0) = 0``). For controllers that
  learn no theta the integral term is zero and ``W_k = V_k(T)``.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from typing import TYPE_CHECKING, Protocol

import numpy as np

if TYPE_CHECKING:
    from numpy.typing import ArrayLike

    from ..models.arm import TwoLinkArm
    from ..trajectories import Trajectory


class TrueSignals(Protocol):
    """The true signals of a trial the interaction metrics read, (N+1, 2) each: angles ``q``
    (rad), velocities ``qd`` (rad/s), accelerations ``qdd`` (rad/s^2) and the contact force
    ``force`` (N, x and y); a :class:`~rehab_ilc.simulation.result.TrialLog` has them."""

    q: np.ndarray
    qd: np.ndarray
    qdd: np.ndarray
    force: np.ndarray


def reference_torque(arm: TwoLinkArm, trajectory: Trajectory, tau_repeating: np.ndarray | None = None) -> np.ndarray:
    """tau*(t_i) (N+1, 2): the torque that produces the desired motion exactly (N m), with the
    repeating disturbance when given.

    Parameters
    ----------
    arm : TwoLinkArm
        The arm model.
    trajectory : Trajectory
        The desired motion: ``q``, ``qd``, ``qdd`` (N+1, 2).
    tau_repeating : numpy.ndarray, optional
        (N+1, 2) the repeating disturbance (N m), added.

    Returns
    -------
    numpy.ndarray
        (N+1, 2) tau* = M(q_d) q_d'' + C(q_d, q_d') q_d' + G(q_d) (+ tau_repeating) (N m).
    """
    from ..models.arm import inverse_dynamics_series

    tau = np.empty_like(trajectory.q)
    inverse_dynamics_series(
        arm.params,
        np.ascontiguousarray(trajectory.q),
        np.ascontiguousarray(trajectory.qd),
        np.ascontiguousarray(trajectory.qdd),
        tau,
    )
    if tau_repeating is not None:
        tau = tau + tau_repeating
    return tau


def reference_theta(
    arm: TwoLinkArm, trajectory: Trajectory, regressor: str, gamma: np.ndarray, tau_repeating: np.ndarray | None = None
) -> np.ndarray:
    """theta_ref(t_i) (N+1, m), see the module docstring.

    Parameters
    ----------
    arm : TwoLinkArm
        The arm model.
    trajectory : Trajectory
        The desired motion: ``q``, ``qd``, ``qdd`` (N+1, 2).
    regressor : str
        The regressor's name (``"paper"``, ``"gravity"``, ``"none"``), psi of phi_d.
    gamma : numpy.ndarray
        (m, m) the learning gain Gamma.
    tau_repeating : numpy.ndarray, optional
        (N+1, 2) the repeating disturbance (N m), part of tau*.

    Returns
    -------
    numpy.ndarray
        (N+1, m) theta_ref, the minimum Gamma^-1-norm solution of ``phi_d theta = tau*``.
    """
    from ..control.laws import REGRESSORS, regressor_series

    code, ncols = REGRESSORS[regressor]
    n = trajectory.n_samples
    psi = np.zeros((n, 2, ncols))
    regressor_series(code, trajectory.q, trajectory.qd, psi)
    phi = np.concatenate([psi, np.zeros((n, 2, 1))], axis=2)
    tau_star = reference_torque(arm, trajectory, tau_repeating)
    a = phi @ gamma @ phi.transpose(0, 2, 1)  # (n, 2, 2), symmetric
    det = a[:, 0, 0] * a[:, 1, 1] - a[:, 0, 1] * a[:, 1, 0]
    ok = np.abs(det) > 1e-12 * np.maximum(np.abs(a).max(axis=(1, 2)) ** 2, 1e-300)
    inv = np.empty_like(a)
    inv[:, 0, 0], inv[:, 1, 1] = a[:, 1, 1], a[:, 0, 0]
    inv[:, 0, 1], inv[:, 1, 0] = -a[:, 0, 1], -a[:, 1, 0]
    inv[ok] /= det[ok, None, None]
    if not ok.all():  # singular samples (a regressor without columns there): the pseudo-inverse
        inv[~ok] = np.linalg.pinv(a[~ok])
    lam = (inv @ tau_star[:, :, None])[:, :, 0]
    return (gamma @ (phi.transpose(0, 2, 1) @ lam[:, :, None]))[:, :, 0]


def composite_energy(
    arm: TwoLinkArm,
    kp: ArrayLike,
    q_end: np.ndarray,
    e_end: np.ndarray,
    ed_end: np.ndarray,
    theta: np.ndarray | None = None,
    theta_ref: np.ndarray | None = None,
    gamma=None,
    dt=None,
) -> float:
    """W_k of eq. 6-7 at t = T (J-like units: N m rad).

    Parameters
    ----------
    arm : TwoLinkArm
        The arm model, for M(q).
    kp : array_like
        (2,) the diagonal of K_P (N m/rad).
    q_end : numpy.ndarray
        (2,) the final angles (rad), where M(q) is taken.
    e_end : numpy.ndarray
        (2,) the final angle errors (rad).
    ed_end : numpy.ndarray
        (2,) the final velocity errors (rad/s).
    theta : numpy.ndarray, optional
        (N+1, m) the trial's theta; None: no integral term (a controller that learns no theta).
    theta_ref : numpy.ndarray, optional
        (N+1, m) theta_ref (:func:`reference_theta`); needed with ``theta``.
    gamma : numpy.ndarray, optional
        (m, m) Gamma; needed with ``theta``.
    dt : float, optional
        The sample period (s) of the integral (trapezoidal rule); needed with ``theta``.

    Returns
    -------
    float
        W_k = V_k(T) + 1/2 int_0^T theta~^T Gamma^-1 theta~ dt.
    """
    M = arm.mass_matrix(q_end)
    w = 0.5 * ed_end @ M @ ed_end + 0.5 * e_end @ (np.asarray(kp) * e_end)
    if theta is not None:
        err = theta_ref - theta
        quad = ((err @ np.linalg.inv(gamma)) * err).sum(axis=1)
        w += 0.5 * float(np.trapezoid(quad, dx=dt))
    return float(w)


def trial_metrics(e: np.ndarray, ed: np.ndarray) -> dict:
    """RMS and peak errors per joint from the true errors (N+1, 2).

    Parameters
    ----------
    e : numpy.ndarray
        (N+1, 2) the true angle errors ``q_d - q`` (rad).
    ed : numpy.ndarray
        (N+1, 2) the true velocity errors ``q_d' - q'`` (rad/s).

    Returns
    -------
    dict
        ``rms_error``, ``max_error`` (rad) and ``rms_velocity_error`` (rad/s), lists of 2.
    """
    return {
        "rms_error": np.sqrt(np.mean(e**2, axis=0)).tolist(),
        "max_error": np.max(np.abs(e), axis=0).tolist(),
        "rms_velocity_error": np.sqrt(np.mean(ed**2, axis=0)).tolist(),
    }


def not_increased(before: float, after: float, rtol: float = 1e-9) -> bool:
    """True when ``after <= before`` up to a relative tolerance (False for NaN).

    Parameters
    ----------
    before : float
        The earlier value.
    after : float
        The later value.
    rtol : float, optional
        The relative tolerance: ``after <= before (1 + rtol)`` passes.

    Returns
    -------
    bool
        Whether ``after`` has not increased.
    """
    return bool(after <= before * (1 + rtol) + 1e-300)


def non_increasing(values: Iterable[float], rtol: float = 1e-9) -> bool:
    """True when every value is <= the one before (up to a relative tolerance).

    Parameters
    ----------
    values : iterable of float
        The values, in order (e.g. the energy per trial).
    rtol : float, optional
        The relative tolerance of each comparison (:func:`not_increased`).

    Returns
    -------
    bool
        Whether the sequence is non-increasing (True for fewer than two values).
    """
    v = [float(x) for x in values]
    return all(not_increased(a, b, rtol) for a, b in zip(v, v[1:], strict=False))


def interaction_metrics(
    trajectory: Trajectory,
    log: TrueSignals,
    f_des: np.ndarray,
    lengths: Sequence[float],
    impedance_gains: tuple[np.ndarray, np.ndarray, np.ndarray],
    valid: slice | np.ndarray = slice(None),
) -> dict:
    """Contact-force and target-impedance metrics of one trial, from the true signals.

    ``rms_contact_force``, ``max_contact_force``: per axis x, y (N), of the true cuff force.
    ``rms_impedance_residual``: per joint (N m), RMS over the trial of
    ``M_d e'' + C_d e' + S_d e - J(q)^T (F_d - F)`` with ``e = q_d - q`` (eq. 4 in joint space).

    Parameters
    ----------
    trajectory : Trajectory
        The desired motion: ``q``, ``qd``, ``qdd`` (N+1, 2).
    log : TrueSignals
        The trial's true signals (:class:`TrueSignals`, e.g. a ``TrialLog``).
    f_des : numpy.ndarray
        (N+1, 2) the desired force F_d (N).
    lengths : sequence of float
        The link lengths (m), for J(q).
    impedance_gains : tuple of numpy.ndarray
        The (2,) arrays ``(M_d, C_d, S_d)``: target inertia (kg m^2), damping (N m s/rad) and
        stiffness (N m/rad).
    valid : slice or numpy.ndarray, optional
        The samples counted (an index into the N+1 rows); all by default.

    Returns
    -------
    dict
        ``rms_contact_force``, ``max_contact_force`` (lists of 2, N), ``max_contact_force_norm``
        (float, N, the peak of ``|F|``) and ``rms_impedance_residual`` (list of 2, N m).
    """
    from ..models.arm import TwoLinkArm

    m_d, c_d, s_d = impedance_gains
    kin = TwoLinkArm(lengths=tuple(lengths))
    q, force = log.q[valid], log.force[valid]
    e = trajectory.q[valid] - q
    ed = trajectory.qd[valid] - log.qd[valid]
    edd = trajectory.qdd[valid] - log.qdd[valid]
    df = f_des[valid] - force
    jtf = np.array([kin.jacobian(qi).T @ f for qi, f in zip(q, df, strict=False)])
    residual = m_d * edd + c_d * ed + s_d * e - jtf
    return {
        "rms_contact_force": np.sqrt(np.mean(force**2, axis=0)).tolist(),
        "max_contact_force": np.max(np.abs(force), axis=0).tolist(),
        "max_contact_force_norm": float(np.max(np.hypot(force[:, 0], force[:, 1]))),
        "rms_impedance_residual": np.sqrt(np.mean(residual**2, axis=0)).tolist(),
    }

"""Can a loop sampled at ``dt`` carry these gains? Checked before a session starts.

The within-trial part of eq. 5 is a hidden derivative gain: ``phi theta_k`` contains
``phi Gamma phi^T e'``, so the loop feels ``K_D,eff = K_D + phi Gamma phi^T`` (READING.md,
"what we found"), with the switching column at magnitude 1, plus ``beta_max / eps`` for the
boundary layer with projection (inside the layer ``beta sat(e'/eps)`` is a derivative gain
``beta/eps``). Along the desired trajectory (frozen at each sampled posture), the check
takes the inertia the loop drives, ``M(q_d)`` (plus the patient's limb, which the stiff cuff
carries along), and the largest generalised eigenvalues ``lambda_d = max eig(K_D,eff, M)``,
``lambda_p = max eig(K_P, M)`` (and ``lambda_i`` for K_I): the fastest mode of the loop, per
unit inertia. It computes the spectral radius of that mode's exactly discretised
zero-order-hold loop (RK4 integrates a double integrator exactly), with the muscles'
pressure lag (or what the lag compensation leaves of it) and the valve dead time in the
loop when ``actuator.kind = "pam"``. A radius >= 1 means the sampled loop diverges on that
axis: the session is refused. Taking the largest eigenvalues of K_P and K_D,eff together is
conservative when they point along different axes.

For PID-type ILC with look-ahead it also checks the learning condition of the lifted
system: every eigenvalue of the diagonal blocks of ``I - L G``,
``1 - eig(M^-1 (L_P dt^2/2 + L_D dt))``, must lie in (-1, 1) along the trajectory
(Bristow, Tharayil & Alleyne 2006). That condition is necessary, not sufficient: it rules out
eventual divergence, not transient growth.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np

from .laws import n_theta


class StabilityError(ValueError):
    """The gains cannot be carried by a loop sampled at this control period."""


@dataclass(frozen=True)
class StabilityReport:
    spectral_radius: float   # worst over the trajectory
    time: float              # s, where along the trajectory it is worst
    lambda_p: float          # 1/s^2, max eig(K_P, M) there
    lambda_d: float          # 1/s, max eig(K_D,eff, M) there
    kd_eff: float            # N m s/rad, max over the trajectory of lambda_max(K_D,eff)
    inertia: float           # kg m^2, smallest eigenvalue of M there
    ilc_radius: float | None
    dt: float

    @property
    def stable(self) -> bool:
        return self.spectral_radius < 1.0 and (self.ilc_radius is None or self.ilc_radius < 1.0)


def sampled_pid_radius(kp: float, kd: float, ki: float, inertia: float, dt: float,
                       lag: float = 0.0, dead_steps: int = 0) -> float:
    """Spectral radius of a sampled PID loop around ``inertia * x'' = tau`` at period ``dt``.

    At each sample ``z+ = z + dt x``, ``u = -kp x - kd v - ki z+``; ``u`` reaches the actuator
    ``dead_steps`` periods later and is held; the actuator delivers ``tau`` through a
    first-order lag ``tau' = (u - tau)/lag`` (``lag = 0``: ideal, ``tau = u``). The plant
    and lag are discretised exactly (matrix exponential).
    """
    from scipy.linalg import expm

    if lag > 0:
        ac = np.array([[0, 1, 0], [0, 0, 1 / inertia], [0, 0, -1 / lag]], float)
        bc = np.array([0, 0, 1 / lag], float)
    else:
        ac = np.array([[0, 1], [0, 0]], float)
        bc = np.array([0, 1 / inertia], float)
    ns = ac.shape[0]
    big = np.zeros((ns + 1, ns + 1))
    big[:ns, :ns], big[:ns, ns] = ac * dt, bc * dt
    e = expm(big)
    ad, bd = e[:ns, :ns], e[:ns, ns]
    # state: plant (ns), integrator z, then the dead_steps commands in flight (oldest last)
    nz = 1 if ki else 0
    dim = ns + nz + dead_steps
    A = np.zeros((dim, dim))
    # the command computed now, as a row over the current state
    u_row = np.zeros(dim)
    u_row[0] = -(kp + ki * dt)
    u_row[1] = -kd
    if nz:
        u_row[ns] = -ki
    applied = u_row if dead_steps == 0 else np.eye(dim)[ns + nz + dead_steps - 1]
    A[:ns, :ns] = ad
    A[:ns] += np.outer(bd, applied)
    if nz:
        A[ns, 0], A[ns, ns] = dt, 1.0
    if dead_steps:
        A[ns + nz] = u_row
        for d in range(1, dead_steps):
            A[ns + nz + d, ns + nz + d - 1] = 1.0
    return float(np.max(np.abs(np.linalg.eigvals(A))))


def derivative_gain_series(ctrl_cfg, trajectory) -> np.ndarray:
    """K_D,eff(t_i) - K_D = phi Gamma phi^T (+ beta_max/eps I), worst sign pattern (N+1, 2, 2), N m s/rad."""
    from .laws import REGRESSORS, regressor_series

    m = n_theta(ctrl_cfg.regressor)
    gamma = ctrl_cfg.gamma_matrix(m)
    psi = np.zeros((trajectory.n_samples, 2, m - 1))
    regressor_series(REGRESSORS[ctrl_cfg.regressor][0], trajectory.q, trajectory.qd, psi)
    best, worst = None, -1.0
    for signs in ((1.0, 1.0), (1.0, -1.0)):
        phi = np.concatenate([psi, np.broadcast_to(np.array(signs)[None, :, None], (psi.shape[0], 2, 1))], axis=2)
        gain = phi @ gamma @ phi.transpose(0, 2, 1)
        top = float(np.max(np.linalg.eigvalsh(gain)[:, -1]))
        if top > worst:
            best, worst = gain, top
    if ctrl_cfg.switching == "sat" and ctrl_cfg.projection:
        best = best + float(ctrl_cfg.theta_bound_vector(m)[-1]) / ctrl_cfg.eps * np.eye(2)
    return best


def _driven_inertia(cfg, arm, trajectory, idx) -> np.ndarray:
    """M(q_d(t_i)) for the sampled indices, plus the patient's limb when there is one."""
    return _driven_inertia_at(cfg, arm, trajectory.q[idx])


def _driven_inertia_at(cfg, arm, postures) -> np.ndarray:
    """M(q) at each posture (P, 2), plus the patient's limb when there is one: (P, 2, 2)."""
    from ..models.arm import TwoLinkArm

    Ms = np.array([arm.mass_matrix(q) for q in postures])
    if cfg.patient.enabled:
        p = cfg.patient
        limb = TwoLinkArm(masses=p.masses, lengths=cfg.arm.lengths, com=p.com, inertias=p.inertias, gravity=0.0)
        Ms = Ms + np.array([limb.mass_matrix(q) for q in postures])
    return Ms


def valve_delay(actuator, dt: float) -> tuple[float, int]:
    """What the valves put between a command and its pressure, as the sampled loop sees it:
    the first-order lag left after the lead-lag compensation (s; the whole ``actuator.lag``
    without it) and the dead time in whole periods of ``dt``; ``(0.0, 0)`` for a torque actuator."""
    if actuator.kind != "pam":
        return 0.0, 0
    lag = actuator.compensation_filter if actuator.lag_compensation else actuator.lag
    return lag, int(round(actuator.dead_time / dt))


def hold_radius(cfg, arm, postures=25) -> tuple[float, float]:
    """The sampled-loop spectral radius of the real-time loop's hold law (``realtime.hold_kp``,
    ``hold_kd``, ``hold_ki``: PID around the inverse dynamics, through the valves' lag as the
    lead compensation leaves it and their dead time) at the worst posture within the safety
    joint limits (M depends on the elbow angle only): ``(radius, elbow angle)``; stable below 1."""
    rt, sf, a, dt = cfg.realtime, cfg.safety, cfg.actuator, cfg.simulation.dt
    lag, dead = valve_delay(a, dt)
    elbow = np.linspace(sf.joint_min[1], sf.joint_max[1], postures)
    Ms = _driven_inertia_at(cfg, arm, np.stack([np.zeros_like(elbow), elbow], axis=1))
    gains = [_max_gen_eigs(np.broadcast_to(np.diag(g), Ms.shape), Ms) for g in (rt.hold_kp, rt.hold_kd, rt.hold_ki)]
    radii = [sampled_pid_radius(lp, ld, li, 1.0, dt, lag, dead) for lp, ld, li in zip(*gains)]
    i = int(np.argmax(radii))
    return float(radii[i]), float(elbow[i])


def _max_gen_eigs(K, M) -> np.ndarray:
    """Largest generalised eigenvalue of each (K, M) pair, M SPD and K symmetric: (P,) from (P, 2, 2)."""
    return np.max(np.linalg.eigvals(np.linalg.solve(M, K)).real, axis=-1)


def check_stability(cfg, trajectory, arm, mode: str | None = None, samples: int = 100) -> StabilityReport:
    """Check ``cfg`` (a :class:`rehab_ilc.io.config.Config`); raise, warn or pass per ``mode``.

    ``mode`` defaults to ``cfg.simulation.stability_check`` ("error", "warn" or "off");
    ``samples`` postures along the trajectory are checked.
    """
    mode = mode or cfg.simulation.stability_check
    c = cfg.controller
    dt = cfg.simulation.dt
    n = trajectory.n_samples
    idx = np.unique(np.linspace(0, n - 1, min(samples, n)).round().astype(int))
    Ms = _driven_inertia(cfg, arm, trajectory, idx)
    Kp, Kd = np.diag(c.kp), np.diag(c.kd)
    Ki = np.diag(c.ki) if c.kind == "pid" else np.zeros((2, 2))
    hidden = None
    if c.kind in ("ailc", "combined") and c.theta_update == "in_trial":
        hidden = derivative_gain_series(c, trajectory)
    a = cfg.actuator
    lag, dead = valve_delay(a, dt)
    Kd_eff = np.broadcast_to(Kd, (len(idx), 2, 2)) if hidden is None else Kd + hidden[idx]
    kd_eff = float(np.max(np.linalg.eigvalsh(Kd_eff)[:, -1]))
    lp = _max_gen_eigs(np.broadcast_to(Kp, Ms.shape), Ms)
    ld = _max_gen_eigs(Kd_eff, Ms)
    li = _max_gen_eigs(np.broadcast_to(Ki, Ms.shape), Ms) if c.kind == "pid" else np.zeros(len(idx))
    # the radius grows with both gains: the worst posture is among those where one of them peaks
    candidates = np.unique(np.concatenate([np.argsort(ld)[-3:], np.argsort(lp)[-3:], np.argsort(li)[-1:]]))
    worst = None
    for c_i in candidates:
        rho = sampled_pid_radius(lp[c_i], ld[c_i], li[c_i], 1.0, dt, lag, dead)
        if worst is None or rho > worst[0]:
            worst = (rho, float(trajectory.t[idx[c_i]]), float(lp[c_i]), float(ld[c_i]),
                     float(np.linalg.eigvalsh(Ms[c_i])[0]))
    ilc_radius = None
    if c.kind == "pid_ilc" and c.lookahead:
        L = np.diag(np.asarray(c.l_p) * dt * dt / 2 + np.asarray(c.l_d) * dt)
        lam = np.linalg.eigvals(np.linalg.solve(Ms, np.broadcast_to(L, Ms.shape))).real
        ilc_radius = float(np.max(np.abs(1 - lam)))
    radius, t_worst, lp, ld, m_worst = worst
    report = StabilityReport(radius, t_worst, lp, ld, kd_eff, m_worst, ilc_radius, dt)
    enforce_stability(report, cfg, mode)
    return report


def enforce_stability(report: StabilityReport, cfg, mode: str | None = None) -> None:
    """Raise, warn or pass on ``report`` (of :func:`check_stability` for ``cfg``) per ``mode``
    (default ``cfg.simulation.stability_check``): apart, so that a report computed once and
    shared (the session's setup cache) still warns every session that runs it."""
    mode = mode or cfg.simulation.stability_check
    if mode == "off" or report.stable:
        return
    a = cfg.actuator
    pam = a.kind == "pam"
    dt = report.dt
    lag, dead = valve_delay(a, dt)
    radius, t_worst, lp, ld = report.spectral_radius, report.time, report.lambda_p, report.lambda_d
    kd_eff, m_worst, ilc_radius = report.kd_eff, report.inertia, report.ilc_radius
    if radius >= 1.0:
        msg = (
            f"controller gains: a loop sampled at simulation.dt = {dt:g} s"
            + (f" through muscles with a {lag * 1e3:g} ms pressure lag and a {dead}-period dead time" if pam else "")
            + f" cannot carry them: at t = {t_worst:.3f} s of the trajectory the effective derivative gain "
            f"K_D + phi Gamma phi^T (up to {kd_eff:.4g} N m s/rad) over the inertia it drives "
            f"(smallest {m_worst:.4g} kg m^2) is {ld:.4g} 1/s, with K_P/M {lp:.4g} 1/s^2: sampled-loop spectral "
            f"radius {radius:.4f} >= 1"
            + ("" if pam else f" (without delay, a sampled loop carries K_D/M below about {2 / dt:.4g} 1/s)")
            + ". Reduce controller.kd / controller.kp / controller.gamma, or reduce simulation.dt."
        )
    else:
        msg = (
            f"controller.l_p / controller.l_d: the PID-ILC learning gain is too large for dt = {dt:g} s: "
            f"the lifted learning matrix has an eigenvalue 1 - eig(M^-1 (L_P dt^2/2 + L_D dt)) of magnitude "
            f"{ilc_radius:.4f} >= 1 along the trajectory; reduce controller.l_d."
        )
    if mode == "warn":
        warnings.warn(msg, RuntimeWarning, stacklevel=3)
        return
    raise StabilityError(msg + " (set simulation.stability_check = \"warn\" to run anyway)")

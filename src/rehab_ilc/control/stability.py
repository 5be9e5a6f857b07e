"""Can a loop sampled at ``dt`` carry these gains? Checked before a session starts.

The within-trial part of eq. 5 is a hidden derivative gain: ``phi theta_k`` contains
``phi Gamma phi^T e'``, so the loop feels ``K_D + phi Gamma phi^T`` (READING.md, "what we
found"). The check takes the worst case along the desired trajectory,
``k_d,eff = lambda_max(K_D + max_t phi Gamma phi^T)`` with the switching column at magnitude 1
(plus ``beta_max / eps`` for the boundary layer with projection: inside the layer
``beta sat(e'/eps)`` is a derivative gain ``beta/eps``),
puts it with ``K_P`` (and ``K_I``) around the arm's smallest inertia ``lambda_min(M)`` — the
most sensitive axis — and computes the spectral radius of the exactly discretised
zero-order-hold loop on that double integrator (RK4 integrates a double integrator exactly),
with the muscles' pressure lag and valve dead time in the loop when ``actuator.kind = "pam"``.
A radius >= 1 means the sampled loop diverges on that axis: the session is refused.

For PID-type ILC with look-ahead it also checks the learning condition of the lifted
system: every diagonal entry of ``I - L G``, ``1 - (L_P dt^2/2 + L_D dt) / m``, must lie in
(-1, 1) for every inertia ``m`` the arm can present (Bristow, Tharayil & Alleyne 2006).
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
    spectral_radius: float
    kp_eff: float
    kd_eff: float
    ki_eff: float
    inertia_min: float
    inertia_max: float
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


def max_regressor_gain(ctrl_cfg, trajectory) -> float:
    """max over the trajectory of lambda_max(phi Gamma phi^T), switching column at 1 (N m s/rad)."""
    from .laws import REGRESSORS, regressor_series

    m = n_theta(ctrl_cfg.regressor)
    gamma = ctrl_cfg.gamma_matrix(m)
    psi = np.zeros((trajectory.n_samples, 2, m - 1))
    regressor_series(REGRESSORS[ctrl_cfg.regressor][0], trajectory.q, trajectory.qd, psi)
    worst = 0.0
    for signs in ((1.0, 1.0), (1.0, -1.0)):
        phi = np.concatenate([psi, np.broadcast_to(np.array(signs)[None, :, None], (psi.shape[0], 2, 1))], axis=2)
        gain = np.einsum("tia,ab,tjb->tij", phi, gamma, phi)
        worst = max(worst, float(np.max(np.linalg.eigvalsh(gain)[:, -1])))
    return worst


def _inertia_range(cfg, arm) -> tuple[float, float]:
    """Smallest and largest eigenvalue of the inertia the loop drives, over all q2.

    With a patient, the cuff is stiff enough at the loop's frequencies to carry the limb
    along: its joint-space inertia adds to the arm's.
    """
    from ..models.arm import TwoLinkArm

    limb = None
    if cfg.patient.enabled:
        p = cfg.patient
        limb = TwoLinkArm(masses=p.masses, lengths=cfg.arm.lengths, com=p.com, inertias=p.inertias, gravity=0.0)
    lo, hi = np.inf, 0.0
    for q2 in np.linspace(-np.pi, np.pi, 361):
        M = arm.mass_matrix((0.0, q2))
        if limb is not None:
            M = M + limb.mass_matrix((0.0, q2))
        ev = np.linalg.eigvalsh(M)
        lo, hi = min(lo, float(ev[0])), max(hi, float(ev[-1]))
    return lo, hi


def check_stability(cfg, trajectory, arm, mode: str | None = None) -> StabilityReport:
    """Check ``cfg`` (a :class:`rehab_ilc.io.config.Config`); raise, warn or pass per ``mode``.

    ``mode`` defaults to ``cfg.simulation.stability_check`` ("error", "warn" or "off").
    """
    mode = mode or cfg.simulation.stability_check
    c = cfg.controller
    dt = cfg.simulation.dt
    kp = float(max(c.kp))
    kd = float(max(c.kd))
    ki = float(max(c.ki)) if c.kind == "pid" else 0.0
    if c.kind in ("ailc", "combined"):
        kd += max_regressor_gain(c, trajectory)
        if c.switching == "sat" and c.projection:
            # beta sat(e'/eps) is a derivative gain beta/eps inside the boundary layer
            kd += float(c.theta_bound_vector(n_theta(c.regressor))[-1]) / c.eps
    m_lo, m_hi = _inertia_range(cfg, arm)
    pam = cfg.actuator.kind == "pam"
    lag = cfg.actuator.lag if pam else 0.0
    dead = int(round(cfg.actuator.dead_time / dt)) if pam else 0
    radius = sampled_pid_radius(kp, kd, ki, m_lo, dt, lag, dead)
    ilc_radius = None
    if c.kind == "pid_ilc" and c.lookahead:
        g = (max(c.l_p) * dt * dt / 2 + max(c.l_d) * dt)
        ilc_radius = max(abs(1 - g / m) for m in (m_lo, m_hi))
    report = StabilityReport(radius, kp, kd, ki, m_lo, m_hi, ilc_radius, dt)
    if mode == "off" or report.stable:
        return report
    if radius >= 1.0:
        # largest derivative gain this dt carries on the smallest inertia, for the message
        msg = (
            f"controller gains: a loop sampled at simulation.dt = {dt:g} s"
            + (f" through muscles with a {lag * 1e3:g} ms pressure lag and a {dead}-period dead time" if pam else "")
            + " cannot carry them: effective "
            f"derivative gain K_D + phi Gamma phi^T = {kd:.4g} N m s/rad (K_P = {kp:.4g}) on the arm's smallest "
            f"inertia {m_lo:.4g} kg m^2 gives a sampled-loop spectral radius {radius:.4f} >= 1. "
            f"Reduce controller.kd / controller.gamma (the derivative gain must stay below about "
            f"{2 * m_lo / dt:.4g} N m s/rad at this dt) or reduce simulation.dt."
        )
    else:
        msg = (
            f"controller.l_p / controller.l_d: the PID-ILC learning gain is too large for dt = {dt:g} s: "
            f"the lifted learning matrix has |1 - (L_P dt^2/2 + L_D dt)/m| = {ilc_radius:.4f} >= 1 "
            f"for inertias in [{m_lo:.4g}, {m_hi:.4g}] kg m^2; keep L_D below about {2 * m_lo / dt:.4g}."
        )
    if mode == "warn":
        warnings.warn(msg, RuntimeWarning, stacklevel=2)
        return report
    raise StabilityError(msg + " (set simulation.stability_check = \"warn\" to run anyway)")

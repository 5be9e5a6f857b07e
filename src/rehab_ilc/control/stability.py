"""Can a loop sampled at ``dt`` carry these gains? Checked before a session starts.

The within-trial part of eq. 5 is a hidden derivative gain: ``phi theta_k`` contains
``phi Gamma phi^T e'``, so the loop feels ``K_D,eff = K_D + phi Gamma phi^T`` (docs/decisions.md,
"what we found"), with the switching column at magnitude 1, plus ``beta_max / eps`` for the
boundary layer with projection (inside the layer ``beta sat(e'/eps)`` is a derivative gain
``beta/eps``). Along the desired trajectory (frozen at each sampled posture), the check
takes the inertia the loop drives, ``M(q_d)`` (plus the patient's limb, which the stiff cuff
carries along), and the largest generalised eigenvalues ``lambda_d = max eig(K_D,eff, M)``,
``lambda_p = max eig(K_P, M)`` (and ``lambda_i`` for K_I): the fastest mode of the loop, per
unit inertia. It computes the spectral radius of that mode's exactly discretised
zero-order-hold loop (RK4 integrates a double integrator exactly), with the muscles'
pressure lag (or what the lag compensation leaves of it) and the valve dead time in the
loop when ``actuator.kind = "pam"``. A radius >= 1 means the sampled loop is unstable on that
axis: the session is refused. Taking the largest eigenvalues of K_P and K_D,eff together is
conservative when they point along different axes.

The boundary layer's beta is taken at its bound (``controller.theta_bound``'s last entry),
because that is where it goes once the loop cannot carry it. Its update
``gamma_beta sum_j sat(e_j'/eps) e_j'`` is never negative, so only forgetting pulls beta
down; the first trials' errors push it up (on the ``robust`` preset to about 2 N m in its
first trial, past 4 within ten). Once ``beta/eps`` is more than the loop carries at some
posture, the loop oscillates there at half the sampling rate; the oscillation swings e'
through the layer, feeds the update and drives beta on to its bound. It stays bounded (outside the layer
``beta sat`` is no gain at all): a loop that cannot carry its boundary layer does not diverge,
it chatters, e' swinging by about eps and the torque by about beta from one period to the
next, while the position error can stay well inside the tracking bar. The ``robust`` preset
with a bound of 20 at 1 ms (the loop carries 4.16) chatters from trial 10 on, and beta
reaches 20 by trial 110; tests/control/test_stability.py checks refusal against chatter or
divergence, and acceptance against convergence, over kd, Gamma, dt and the bound. Where the
loop carries more than the errors ever push beta to (the ``robust`` preset at 0.5 ms
carries 9.9; a quiet session leaves beta near 5), a refused bound can run clean: the check
is conservative there, by a factor that depends on what the session meets (a non-repeating
disturbance of 5 N m takes beta past 9.9 and the loop chatters). A refusal that the bound on
beta alone causes names the bound that passes (:func:`largest_stable_beta`). Without
projection nothing bounds beta and no boundary-layer gain is counted: such a law can pass
and still chatter later, when beta has grown (README, the ablation). Not counted either: with
psi on the measured state, ``theta_3 q_1' + theta_4 q_2'`` feeds the measured velocity back
with gains ``-theta_3, -theta_4`` on e'. Their updates are not one-signed like beta's, and
they settle where they fit the arm, far inside their bounds (on the ``robust`` preset within
-5.2..1.2 and -1.3..2.0 N m s/rad along the trajectory, bounds 40 and 10), so the bounds would
be no measure of them.

For PID-type ILC with look-ahead it also checks the learning condition of the lifted
system: every eigenvalue of the diagonal blocks of ``I - L G``,
``1 - eig(M^-1 (L_P dt^2/2 + L_D dt))``, must lie in (-1, 1) along the trajectory
(Bristow, Tharayil & Alleyne 2006). That condition is necessary, not sufficient: it rules out
eventual divergence, not transient growth.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from .laws import n_theta
from .registry import get as get_law

if TYPE_CHECKING:
    from ..io.config import ActuatorConfig, Config, ControllerConfig
    from ..models.arm import TwoLinkArm
    from ..trajectories import Trajectory


# a first-order lag shorter than a millionth of the control period is taken as none: its
# exact discretisation differs from the ideal loop's by about lag/dt, and exp(-dt/lag) underflows
_LAG_RESOLVED = 1e6


class StabilityError(ValueError):
    """The gains cannot be carried by a loop sampled at this control period."""


@dataclass(frozen=True)
class StabilityReport:
    spectral_radius: float  # worst over the trajectory
    time: float  # s, where along the trajectory it is worst
    lambda_p: float  # 1/s^2, max eig(K_P, M) there
    lambda_d: float  # 1/s, max eig(K_D,eff, M) there
    kd_eff: float  # N m s/rad, max over the trajectory of lambda_max(K_D,eff)
    inertia: float  # kg m^2, smallest eigenvalue of M there
    ilc_radius: float | None
    dt: float
    beta_bound: float | None = None  # N m, the boundary layer's beta counted (its bound); None: no such term
    beta_limit: float | None = None  # N m, the largest bound on beta that passes, when that bound is what fails

    @property
    def stable(self) -> bool:
        """Whether the sampled loop (spectral radius) and, when checked, the ILC learning
        condition are both below 1.

        Returns
        -------
        bool
            True when the session may run.
        """
        return self.spectral_radius < 1.0 and (self.ilc_radius is None or self.ilc_radius < 1.0)


def sampled_pid_radius(
    kp: float, kd: float, ki: float, inertia: float, dt: float, lag: float = 0.0, dead_steps: int = 0
) -> float:
    """Spectral radius of a sampled PID loop around ``inertia * x'' = tau`` at period ``dt``.

    At each sample ``z+ = z + dt x``, ``u = -kp x - kd v - ki z+``; ``u`` reaches the actuator
    ``dead_steps`` periods later and is held; the actuator delivers ``tau`` through a
    first-order lag ``tau' = (u - tau)/lag`` (``lag = 0``: ideal, ``tau = u``). The plant
    and lag are discretised exactly (matrix exponential).

    Parameters
    ----------
    kp : float
        Proportional gain (N m/rad; per unit inertia, 1/s^2, with ``inertia = 1``).
    kd : float
        Derivative gain (N m s/rad; per unit inertia, 1/s).
    ki : float
        Integral gain (N m/(rad s); per unit inertia, 1/s^3); 0: no integrator in the loop.
    inertia : float
        The inertia the loop drives (kg m^2).
    dt : float
        The control period (s).
    lag : float, optional
        The actuator's first-order lag (s); 0 (or below a millionth of ``dt``): none.
    dead_steps : int, optional
        The dead time, in whole control periods.

    Returns
    -------
    float
        The spectral radius of the sampled loop, stable below 1; ``inf`` when a gain or the
        inertia is not finite.
    """
    from scipy.linalg import expm

    if not all(np.isfinite(g) for g in (kp, kd, ki, inertia)):
        return math.inf  # a gain past what a float holds (a huge gain, a layer eps near 0): no loop carries it
    if lag > 0 and dt / lag > _LAG_RESOLVED:
        lag = 0.0  # a lag this short is over within the period: the ideal loop, to rounding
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


def boundary_layer_beta(ctrl_cfg: ControllerConfig) -> float | None:
    """The beta the check assumes in the boundary layer's derivative gain ``beta/eps``: the
    projection's bound on theta's last entry (N m), or None when the law has no such term
    (``switching = "sign"``, or no projection: then nothing bounds beta and none is counted).

    Parameters
    ----------
    ctrl_cfg : ControllerConfig
        The configuration's ``[controller]`` section.

    Returns
    -------
    float or None
        beta (N m), or None.
    """
    if ctrl_cfg.switching == "sat" and ctrl_cfg.projection:
        return float(ctrl_cfg.theta_bound_vector(n_theta(ctrl_cfg.regressor))[-1])
    return None


def derivative_gain_series(ctrl_cfg: ControllerConfig, trajectory: Trajectory, beta: float | None = None) -> np.ndarray:
    """K_D,eff(t_i) - K_D = phi Gamma phi^T (+ beta/eps I), worst sign pattern (N+1, 2, 2), N m s/rad.

    Parameters
    ----------
    ctrl_cfg : ControllerConfig
        The configuration's ``[controller]`` section (regressor, Gamma, ``eps``).
    trajectory : Trajectory
        The desired trajectory; phi is evaluated along ``q``, ``qd`` (N+1, 2).
    beta : float, optional
        The boundary layer's beta (N m); defaults to :func:`boundary_layer_beta` (the bound);
        give one to ask about another (0: no boundary-layer gain).

    Returns
    -------
    numpy.ndarray
        (N+1, 2, 2) the gain phi Gamma phi^T (+ beta/eps I) at each sample (N m s/rad), for the
        sign pattern of the switching column whose largest eigenvalue along the trajectory is
        the largest; all ``inf`` when that gain is not finite.
    """
    from .laws import REGRESSORS, regressor_series

    m = n_theta(ctrl_cfg.regressor)
    gamma = ctrl_cfg.gamma_matrix(m)
    psi = np.zeros((trajectory.n_samples, 2, m - 1))
    regressor_series(REGRESSORS[ctrl_cfg.regressor][0], trajectory.q, trajectory.qd, psi)
    best: np.ndarray | None = None
    worst = -1.0
    n = psi.shape[0]
    for signs in ((1.0, 1.0), (1.0, -1.0)):
        phi = np.concatenate([psi, np.broadcast_to(np.array(signs)[None, :, None], (n, 2, 1))], axis=2)
        # phi Gamma phi^T: one matrix product for all samples, then the 2 x 2 contractions
        pg = (phi.reshape(2 * n, m) @ gamma).reshape(n, 2, m)
        gain = np.empty((n, 2, 2))
        gain[:, 0, 0] = np.einsum("ij,ij->i", pg[:, 0], phi[:, 0])
        gain[:, 1, 1] = np.einsum("ij,ij->i", pg[:, 1], phi[:, 1])
        gain[:, 0, 1] = gain[:, 1, 0] = np.einsum("ij,ij->i", pg[:, 0], phi[:, 1])  # Gamma is symmetric
        top = float(np.max(_sym2_top_eig(gain)))
        if top > worst:
            best, worst = gain, top
    if best is None:
        # phi Gamma phi^T is positive semidefinite (Gamma SPD): its top eigenvalue is >= 0 > -1, so
        # the first sign pattern sets best unless it is not finite (a gain or an exercise past what a
        # float holds): then the gain is unbounded, and no loop carries it
        best = np.full((n, 2, 2), np.inf)
    if beta is None:
        beta = boundary_layer_beta(ctrl_cfg)
    if beta:
        best = best.copy()
        with np.errstate(over="ignore"):  # a thin layer's beta/eps may overflow: inf, refused
            best[:, [0, 1], [0, 1]] += beta / ctrl_cfg.eps
    return best


def _driven_inertia(cfg, arm, trajectory, idx) -> np.ndarray:
    """M(q_d(t_i)) for the sampled indices, plus the patient's limb when there is one."""
    return _driven_inertia_at(cfg, arm, trajectory.q[idx])


def _driven_inertia_at(cfg, arm, postures) -> np.ndarray:
    """M(q) at each posture (P, 2), plus the patient's limb when there is one: (P, 2, 2)."""
    from ..models.arm import TwoLinkArm, mass_matrix_into

    def inertias(model: TwoLinkArm) -> np.ndarray:
        params, out = model.params, np.empty((len(postures), 2, 2))
        for i, q in enumerate(np.asarray(postures, dtype=np.float64)):
            mass_matrix_into(params, q, out[i])
        return out

    Ms = inertias(arm)
    if cfg.patient.enabled:
        p = cfg.patient
        limb = TwoLinkArm(masses=p.masses, lengths=cfg.arm.lengths, com=p.com, inertias=p.inertias, gravity=0.0)
        Ms = Ms + inertias(limb)
    return Ms


def valve_delay(actuator: ActuatorConfig, dt: float) -> tuple[float, int]:
    """What the valves put between a command and its pressure, as the sampled loop sees it:
    the first-order lag left after the lead-lag compensation (s; the whole ``actuator.lag``
    without it) and the dead time in whole periods of ``dt``; ``(0.0, 0)`` for a torque actuator.

    Parameters
    ----------
    actuator : ActuatorConfig
        The configuration's ``[actuator]`` section.
    dt : float
        The control period (s).

    Returns
    -------
    tuple of (float, int)
        ``(lag, dead_steps)``: the lag (s), ``actuator.compensation_filter`` with the lag
        compensation on, and ``round(actuator.dead_time / dt)``.
    """
    if actuator.kind != "pam":
        return 0.0, 0
    lag = actuator.compensation_filter if actuator.lag_compensation else actuator.lag
    return lag, int(round(actuator.dead_time / dt))


def hold_radius(cfg: Config, arm: TwoLinkArm, postures: int = 25) -> tuple[float, float]:
    """The sampled-loop spectral radius of the real-time loop's hold law (``realtime.hold_kp``,
    ``hold_kd``, ``hold_ki``: PID around the inverse dynamics, through the valves' lag as the
    lead compensation leaves it and their dead time) at the worst posture within the safety
    joint limits (M depends on the elbow angle only): ``(radius, elbow angle)``; stable below 1.

    Parameters
    ----------
    cfg : Config
        The validated configuration: its ``realtime`` hold gains, ``safety`` joint limits,
        ``actuator``, ``patient`` and ``simulation.dt``.
    arm : TwoLinkArm
        The arm whose M(q) the loop drives (plus the patient's limb when there is one).
    postures : int, optional
        The number of elbow angles checked, evenly spaced between the safety joint limits.

    Returns
    -------
    tuple of float
        ``(radius, elbow angle)``: the largest spectral radius and the elbow angle (rad) where
        it is.
    """
    rt, sf, a, dt = cfg.realtime, cfg.safety, cfg.actuator, cfg.simulation.dt
    lag, dead = valve_delay(a, dt)
    elbow = np.linspace(sf.joint_min[1], sf.joint_max[1], postures)
    Ms = _driven_inertia_at(cfg, arm, np.stack([np.zeros_like(elbow), elbow], axis=1))
    gains = [_max_gen_eigs(np.broadcast_to(np.diag(g), Ms.shape), Ms) for g in (rt.hold_kp, rt.hold_kd, rt.hold_ki)]
    radii = [sampled_pid_radius(lp, ld, li, 1.0, dt, lag, dead) for lp, ld, li in zip(*gains, strict=False)]
    i = int(np.argmax(radii))
    return float(radii[i]), float(elbow[i])


def loop_refusal(keys: str, loop: str, cfg: Config, gains, where: str, radius: float, advice: str) -> str:
    """The one-line refusal of a position loop's gains the sampled loop cannot carry (the
    real-time loop's hold law, the therapy's calibration loop).

    Parameters
    ----------
    keys : str
        The keys named, e.g. ``"realtime.hold_kp / hold_kd / hold_ki"``.
    loop : str
        What the loop is, e.g. ``"the hold law of rests, homing and run-ups"``.
    cfg : Config
        The configuration (``simulation.dt``, ``actuator``).
    gains : sequence of sequence of float
        The gains, in the order ``keys`` names them.
    where : str
        Where the radius was found, e.g. ``"at an elbow angle of 0.2 rad"``.
    radius : float
        The sampled loop's spectral radius there.
    advice : str
        What to change.

    Returns
    -------
    str
        The message.
    """
    a = cfg.actuator
    through = f" through muscles with a {a.dead_time * 1e3:g} ms dead time" if a.kind == "pam" else ""
    shown = " / ".join(str(list(g)) for g in gains)
    return (
        f"{keys}: {loop}, sampled at {cfg.simulation.dt:g} s{through}, cannot carry gains {shown} {where} "
        f"(spectral radius {radius:.4f} >= 1); {advice}"
    )


def _sym2_top_eig(S: np.ndarray) -> np.ndarray:
    """The largest eigenvalue of each symmetric 2 x 2 matrix of ``S`` (..., 2, 2), in closed
    form (what ``eigvalsh(S)[..., -1]`` gives, to rounding, without a LAPACK call per matrix)."""
    a, b, d = S[..., 0, 0], 0.5 * (S[..., 0, 1] + S[..., 1, 0]), S[..., 1, 1]
    with np.errstate(over="ignore", invalid="ignore"):  # a gain past what a float holds: inf (or nan), refused
        return 0.5 * (a + d) + np.hypot(0.5 * (a - d), b)


def _max_gen_eigs(K, M) -> np.ndarray:
    """Largest generalised eigenvalue of each (K, M) pair, M SPD and K symmetric: (P,) from (P, 2, 2);
    infinite where K (or M^-1 K) is not finite: a gain past what a float holds."""
    K, M = np.broadcast_arrays(np.asarray(K, float), np.asarray(M, float))
    out = np.full(K.shape[0], np.inf)
    with np.errstate(all="ignore"):
        finite = np.isfinite(K).all(axis=(1, 2)) & np.isfinite(M).all(axis=(1, 2))
        if finite.any():
            X = np.linalg.solve(M[finite], K[finite])
            ok = np.isfinite(X).all(axis=(1, 2))
            top = np.full(len(X), np.inf)
            top[ok] = np.max(np.linalg.eigvals(X[ok]).real, axis=-1)
            out[finite] = top
    return out


class _SampledLoop:
    """The sampled loop of :func:`check_stability` along the trajectory, with the boundary
    layer's beta left free: ``loop(beta)`` is the worst posture's
    ``(radius, t, lambda_p, lambda_d, kd_eff, inertia)``. Everything that does not depend on
    beta (inertias, phi Gamma phi^T, lambda_p, lambda_i) is computed once, so that asking about
    many betas (the largest that passes) costs one generalised eigenproblem per posture each."""

    def __init__(self, cfg, trajectory, arm, samples: int):
        c = cfg.controller
        self.dt = dt = cfg.simulation.dt
        n = trajectory.n_samples
        idx = np.unique(np.linspace(0, n - 1, min(samples, n)).round().astype(int))
        self.t = trajectory.t[idx]
        self.Ms = Ms = _driven_inertia(cfg, arm, trajectory, idx)
        self.lag, self.dead = valve_delay(cfg.actuator, dt)
        Kd = np.broadcast_to(np.diag(c.kd), (len(idx), 2, 2))
        Ki = np.diag(c.ki) if c.kind == "pid" else np.zeros((2, 2))
        # the in-trial update of eq. 5 is the only one that feeds e' back within the trial
        self.adaptive = get_law(c.kind).learns == "theta" and c.theta_update == "in_trial"
        self.kd_base = Kd + derivative_gain_series(c, trajectory, beta=0.0)[idx] if self.adaptive else Kd
        self.eps = c.eps
        self.lp = _max_gen_eigs(np.broadcast_to(np.diag(c.kp), Ms.shape), Ms)
        self.li = _max_gen_eigs(np.broadcast_to(Ki, Ms.shape), Ms) if c.kind == "pid" else np.zeros(len(idx))

    def __call__(self, beta: float = 0.0) -> tuple:
        Kd_eff = self.kd_base.copy()
        if beta:
            with np.errstate(over="ignore"):  # a thin layer's beta/eps may overflow: inf, refused
                Kd_eff[:, [0, 1], [0, 1]] += beta / self.eps
        ld = _max_gen_eigs(Kd_eff, self.Ms)
        lp, li = self.lp, self.li
        # the radius grows with both gains: the worst posture is among those where one of them peaks
        candidates = np.unique(np.concatenate([np.argsort(ld)[-3:], np.argsort(lp)[-3:], np.argsort(li)[-1:]]))
        worst: tuple | None = None
        for i in candidates:
            rho = sampled_pid_radius(lp[i], ld[i], li[i], 1.0, self.dt, self.lag, self.dead)
            if worst is None or rho > worst[0]:
                worst = (rho, i)
        assert worst is not None  # candidates is never empty: at least one posture is sampled
        rho, i = worst
        with np.errstate(invalid="ignore"):
            kd_eff = float(np.max(_sym2_top_eig(Kd_eff)))
        kd_eff = kd_eff if math.isfinite(kd_eff) else math.inf  # inf - inf inside: unbounded all the same
        return (
            float(rho),
            float(self.t[i]),
            float(lp[i]),
            float(ld[i]),
            kd_eff,
            float(np.linalg.eigvalsh(self.Ms[i])[0]),
        )

    def largest_stable_beta(self, beta: float) -> float | None:
        """The largest beta (N m) with radius < 1, to a relative 1e-6, searched from ``beta``
        (below it if it fails, above if it passes); None if even beta = 0 fails."""
        if self(0.0)[0] >= 1.0:
            return None
        lo, hi = 0.0, max(beta, 1e-9)
        # beta/eps grows without bound and the radius with it: a few doublings find a failure
        for _ in range(200):
            if self(hi)[0] >= 1.0:
                break
            lo, hi = hi, 2.0 * hi
        for _ in range(200):  # to 1e-6 relative, or as far as floats resolve the interval
            if hi - lo <= 1e-6 * hi:
                break
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if self(mid)[0] < 1.0 else (lo, mid)
        return lo if lo > 0 else None  # checked to pass: what is reported from it rounds down


def largest_stable_beta(cfg: Config, trajectory: Trajectory, arm: TwoLinkArm, samples: int = 100) -> float | None:
    """The largest bound on beta (``controller.theta_bound``'s last entry, N m) with which
    :func:`check_stability` passes the sampled loop of ``cfg``, its other gains as configured.

    Parameters
    ----------
    cfg : Config
        The validated configuration.
    trajectory : Trajectory
        The desired trajectory, along which the loop is checked.
    arm : TwoLinkArm
        The arm whose M(q) the loop drives.
    samples : int, optional
        The number of postures along the trajectory checked.

    Returns
    -------
    float or None
        The bound (N m), to a relative 1e-6 and checked to pass. None when the law has no
        boundary-layer term (not the in-trial AILC update, not ``switching = "sat"`` with
        projection) or when the loop fails without it.
    """
    beta = boundary_layer_beta(cfg.controller)
    loop = _SampledLoop(cfg, trajectory, arm, samples)
    if beta is None or not loop.adaptive:
        return None
    return loop.largest_stable_beta(beta)


def check_stability(
    cfg: Config, trajectory: Trajectory, arm: TwoLinkArm, mode: str | None = None, samples: int = 100
) -> StabilityReport:
    """Check ``cfg`` (a :class:`rehab_ilc.io.config.Config`); raise, warn or pass per ``mode``.

    The boundary layer's beta is taken at its bound (module docstring: beta gets there
    whenever the layer cannot carry it).

    Parameters
    ----------
    cfg : Config
        The validated configuration.
    trajectory : Trajectory
        The desired trajectory, along which the loop is checked.
    arm : TwoLinkArm
        The arm whose M(q) the loop drives (plus the patient's limb when there is one).
    mode : {"error", "warn", "off"}, optional
        What a failed check does; defaults to ``cfg.simulation.stability_check``.
    samples : int, optional
        The number of postures along the trajectory checked.

    Returns
    -------
    StabilityReport
        The worst posture's spectral radius, where it is and the gains there, the ILC learning
        condition's radius when checked, the bound on beta counted and, when that bound is what
        fails, the largest that passes.

    Raises
    ------
    StabilityError
        With ``mode = "error"``, when the loop cannot carry the gains; the message says what to
        change.

    Warns
    -----
    RuntimeWarning
        The same message, with ``mode = "warn"``.
    """
    mode = mode or cfg.simulation.stability_check
    c = cfg.controller
    dt = cfg.simulation.dt
    loop = _SampledLoop(cfg, trajectory, arm, samples)
    beta = boundary_layer_beta(c) if loop.adaptive else None
    radius, t_worst, lp, ld, kd_eff, m_worst = loop(beta or 0.0)
    beta_limit = None
    if beta and radius >= 1.0:
        # is the bound on beta what makes it fail? Then the advice is the bound that passes
        beta_limit = loop.largest_stable_beta(beta)
    ilc_radius = None
    law = get_law(c.kind)
    if law.learns == "feedforward" and c.lookahead:
        l_p, _, l_d = law.gains(c)
        L = np.diag(np.asarray(l_p) * dt * dt / 2 + np.asarray(l_d) * dt)
        with np.errstate(all="ignore"):
            X = np.linalg.solve(loop.Ms, np.broadcast_to(L, loop.Ms.shape))
        # a learning gain past what a float holds (over the inertia) is unbounded: refused as such
        ilc_radius = float(np.max(np.abs(1 - np.linalg.eigvals(X).real))) if np.isfinite(X).all() else math.inf
    report = StabilityReport(radius, t_worst, lp, ld, kd_eff, m_worst, ilc_radius, dt, beta, beta_limit)
    enforce_stability(report, cfg, mode)
    return report


def _round_sig(x: float, up: bool, digits: int = 3) -> float:
    """``x`` to ``digits`` significant digits, rounded up or down (so that advice derived from a
    value known to pass still passes)."""
    q = 10.0 ** (np.floor(np.log10(x)) - (digits - 1))
    # a representation error can only move the result one step further in the safe direction
    return float((np.ceil if up else np.floor)(x / q) * q)


def _beta_bound_advice(report: StabilityReport, cfg) -> str:
    """What to change when the bound on beta is what the loop cannot carry: the entry of
    ``controller.theta_bound`` and the value that passes, or the boundary layer that does."""
    c = cfg.controller
    m = n_theta(c.regressor)
    bound = c.theta_bound_vector(m)
    beta, limit = report.beta_bound, report.beta_limit
    # only asked for when check_stability searched a limit: for a bound on beta, which it had
    assert beta is not None and limit is not None
    ok = _round_sig(limit, up=False)
    eps_ok = _round_sig(c.eps * beta / limit, up=True)  # beta/eps is what counts
    vector = ", ".join(f"{v:g}" for v in [*bound[:-1], ok])
    return (
        f"controller.theta_bound[{m - 1}] = {beta:g} N m, the bound on beta (the switching column's entry), "
        f"is what the loop cannot carry: inside the boundary layer beta sat(e'/eps) is a derivative gain "
        f"beta/eps of up to {beta / c.eps:.4g} N m s/rad (eps = {c.eps:g} rad/s), and beta does reach its bound: "
        "its update sat(e'/eps) e' is never negative, and once beta/eps is more than the loop carries, the "
        "oscillation the layer sustains at half the sampling rate drives beta there. "
        f"Set controller.theta_bound[{m - 1}] <= {ok:g} (theta_bound = [{vector}]) "
        f"or controller.eps >= {eps_ok:g} rad/s"
    )


def enforce_stability(report: StabilityReport, cfg: Config, mode: str | None = None) -> None:
    """Raise, warn or pass on ``report`` (of :func:`check_stability` for ``cfg``) per ``mode``
    (default ``cfg.simulation.stability_check``): apart, so that a report computed once and
    shared (through a session's Setup) still warns every session that runs it.

    Parameters
    ----------
    report : StabilityReport
        What :func:`check_stability` found.
    cfg : Config
        The configuration it was computed for (its messages name its entries).
    mode : {"error", "warn", "off"}, optional
        What a failed check does; defaults to ``cfg.simulation.stability_check``.

    Raises
    ------
    StabilityError
        With ``mode = "error"``, when ``report`` is not stable.

    Warns
    -----
    RuntimeWarning
        With ``mode = "warn"``, when ``report`` is not stable.
    """
    mode = mode or cfg.simulation.stability_check
    if mode == "off" or report.stable:
        return
    a = cfg.actuator
    pam = a.kind == "pam"
    dt = report.dt
    lag, dead = valve_delay(a, dt)
    radius, t_worst, lp, ld = report.spectral_radius, report.time, report.lambda_p, report.lambda_d
    kd_eff, m_worst, ilc_radius = report.kd_eff, report.inertia, report.ilc_radius
    layer = report.beta_bound is not None
    if radius >= 1.0:
        msg = (
            f"controller gains: a loop sampled at simulation.dt = {dt:g} s"
            + (f" through muscles with a {lag * 1e3:g} ms pressure lag and a {dead}-period dead time" if pam else "")
            + f" cannot carry them: at t = {t_worst:.3f} s of the trajectory the effective derivative gain "
            f"K_D + phi Gamma phi^T"
            + (" + beta/eps" if layer else "")
            + f" (up to {kd_eff:.4g} N m s/rad) over the inertia it drives "
            f"(smallest {m_worst:.4g} kg m^2) is {ld:.4g} 1/s, with K_P/M {lp:.4g} 1/s^2: sampled-loop spectral "
            f"radius {radius:{'.4f' if radius < 1e4 else '.4g'}} >= 1"
            + ("" if pam else f" (without delay, a sampled loop carries K_D/M below about {2 / dt:.4g} 1/s)")
            + ". "
        )
        if report.beta_limit is not None:
            msg += _beta_bound_advice(report, cfg) + ", or reduce simulation.dt."
        else:
            msg += (
                "Reduce controller.kd / controller.kp / controller.gamma"
                + (" / the bound on beta (controller.theta_bound's last entry)" if layer else "")
                + ", or reduce simulation.dt."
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
    raise StabilityError(msg + ' (set simulation.stability_check = "warn" to run anyway)')

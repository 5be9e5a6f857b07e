"""A session: K trials of the same exercise, learning between them.

``for k in trials: trial(plant, controller, trajectory) -> log -> metrics -> learn(log)``.
Each trial starts at the desired initial state plus the configured initial-state error.
A trial that diverges stops the session; every completed trial is kept, and the partial one
is kept too (its rows after the stop are NaN) so nothing recorded is lost.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from ..analysis.metrics import composite_energy, non_increasing, reference_theta, trial_metrics
from ..control.laws import KIND_CODES, REGRESSORS, SWITCH_CODES, ControllerParams, n_theta
from ..control.learning import ZeroPhaseLowPass, pid_ilc_update, theta_update
from ..control.stability import check_stability
from ..trajectories import build_trajectory
from .kernel import OK, STATUS_TEXT, run_trial


def _uses_periodic_q_filter(cfg) -> bool:
    c = cfg.controller
    return c.q_filter_cutoff is not None and c.q_filter_edges == "periodic"


def controller_params(cfg) -> ControllerParams:
    """The compiled law's parameters from a validated config."""
    c = cfg.controller
    m = n_theta(c.regressor)
    bound = c.theta_bound_vector(m)
    return ControllerParams(
        kind=KIND_CODES[c.kind],
        kp=np.asarray(c.kp, float),
        ki=np.asarray(c.ki, float),
        kd=np.asarray(c.kd, float),
        gamma=np.ascontiguousarray(c.gamma_matrix(m)),
        switching=SWITCH_CODES[c.switching],
        eps=float(c.eps),
        forgetting=float(c.forgetting),
        project=bool(c.projection),
        theta_min=-bound,
        theta_max=bound.copy(),
        regressor=REGRESSORS[c.regressor][0],
    )


def repeating_disturbance(cfg, t) -> np.ndarray:
    d = cfg.disturbance
    arg = 2 * math.pi * d.repeating_frequency * t[:, None] + np.asarray(d.repeating_phase)[None, :]
    return np.asarray(d.repeating_offset)[None, :] + np.asarray(d.repeating_amplitude)[None, :] * np.sin(arg)


def nonrepeating_disturbance(cfg, n, dt, rng) -> np.ndarray:
    d = cfg.disturbance
    std = np.asarray(d.nonrepeating_std)
    if not np.any(std > 0):
        return np.zeros((n, 2))
    w = rng.standard_normal((n, 2))
    if d.nonrepeating_cutoff is not None:
        # first-order low-pass, rescaled to keep the configured standard deviation
        a = math.exp(-2 * math.pi * d.nonrepeating_cutoff * dt)
        y = np.empty_like(w)
        y[0] = w[0]
        for i in range(1, n):
            y[i] = a * y[i - 1] + math.sqrt(1 - a * a) * w[i]
        w = y
    return w * std[None, :]


@dataclass
class TrialLog:
    """What one trial recorded: true state, measured errors, torque and the learned estimate."""

    q: np.ndarray
    qd: np.ndarray
    tau: np.ndarray
    e_meas: np.ndarray
    ed_meas: np.ndarray
    theta: np.ndarray
    u_ff: np.ndarray
    completed: bool


@dataclass
class SessionResult:
    """Everything a session produced. ``to_dataset()`` gives the xarray form."""

    config: object
    trajectory: object
    trials: list[TrialLog] = field(default_factory=list)
    iterations: list[dict] = field(default_factory=list)
    diverged: bool = False
    diverged_at: dict | None = None
    stability: object = None

    @property
    def energy_non_increasing(self) -> bool:
        return non_increasing([it["energy"] for it in self.iterations])

    def summary(self) -> dict:
        return {
            "preset": self.config.preset,
            "config": self.config.to_dict(),
            "diverged": self.diverged,
            "diverged_at": self.diverged_at,
            "energy_non_increasing": self.energy_non_increasing,
            "iterations": self.iterations,
        }

    def to_dataset(self):
        from ..io.results import session_dataset

        return session_dataset(self)


def simulate(cfg, progress: Callable[[int, dict | None], None] | None = None) -> SessionResult:
    """Run the session described by a validated :class:`~rehab_ilc.io.config.Config`.

    ``progress(k, metrics)`` is called after each trial (metrics None for a diverged one).
    """
    arm = cfg.arm_model()
    p = arm.params
    sim = cfg.simulation
    dt = sim.dt
    traj = build_trajectory(cfg.trajectory, dt)
    if _uses_periodic_q_filter(cfg) and not np.allclose(traj.q[0], traj.q[-1], atol=1e-9):
        from ..io.config import ConfigError

        raise ConfigError(
            "controller.q_filter_edges: \"periodic\" needs a trajectory that ends where it starts "
            f"(q_d(0) = {traj.q[0].tolist()}, q_d(T) = {traj.q[-1].tolist()}); use \"gust\""
        )
    report = check_stability(cfg, traj, arm)
    ctrl = controller_params(cfg)
    c = cfg.controller
    n = traj.n_samples
    m = n_theta(c.regressor)
    q_filter = ZeroPhaseLowPass(c.q_filter_cutoff, c.q_filter_order, dt, c.q_filter_edges)
    rng = np.random.default_rng(cfg.noise.seed)
    tau_rep = repeating_disturbance(cfg, traj.t)
    is_ailc = c.kind == "ailc"
    theta_ref = reference_theta(arm, traj, c.regressor, ctrl.gamma, tau_rep) if is_ailc else None
    x0 = np.concatenate([traj.q[0] + np.asarray(sim.initial_error), traj.qd[0] + np.asarray(sim.initial_velocity_error)])
    q_des = np.ascontiguousarray(traj.q)
    qd_des = np.ascontiguousarray(traj.qd)

    result = SessionResult(config=cfg, trajectory=traj, stability=report)
    u_ff = np.zeros((n, 2))
    theta_prev = np.zeros((n, m))  # theta_{-1} = 0
    nz = cfg.noise
    for k in range(1, sim.iterations + 1):
        noise_q = rng.standard_normal((n, 2)) * nz.position_std if nz.position_std > 0 else np.zeros((n, 2))
        noise_qd = rng.standard_normal((n, 2)) * nz.velocity_std if nz.velocity_std > 0 else np.zeros((n, 2))
        tau_d = tau_rep + nonrepeating_disturbance(cfg, n, dt, rng)
        log = TrialLog(*(np.full((n, w), np.nan) for w in (2, 2, 2, 2, 2, m)), u_ff=u_ff.copy(), completed=False)
        status, i_stop, j_stop = run_trial(
            p, q_des, qd_des, dt, sim.substeps, x0, tau_d, noise_q, noise_qd,
            nz.position_quantum, nz.velocity_quantum, ctrl, u_ff, theta_prev, sim.max_error,
            log.q, log.qd, log.tau, log.theta, log.e_meas, log.ed_meas,
        )
        if not is_ailc:
            log.theta = np.zeros((n, 0))
        result.trials.append(log)
        if status != OK:
            result.diverged = True
            result.diverged_at = {
                "trial": k, "time": float(traj.t[i_stop]), "sample": int(i_stop),
                "joint": int(j_stop) + 1, "reason": STATUS_TEXT[status],
            }
            if progress:
                progress(k, None)
            break
        log.completed = True
        e = traj.q - log.q
        ed = traj.qd - log.qd
        metrics = {"k": k, **trial_metrics(e, ed)}
        metrics["energy"] = composite_energy(
            arm, c.kp, log.q[-1], e[-1], ed[-1],
            theta=log.theta if is_ailc else None, theta_ref=theta_ref, gamma=ctrl.gamma, dt=dt,
        )
        # W_k <= W_{k-1}: the property the convergence proof (eq. 13) asserts
        metrics["energy_non_increasing"] = bool(
            not result.iterations or non_increasing([result.iterations[-1]["energy"], metrics["energy"]]))
        result.iterations.append(metrics)
        if progress:
            progress(k, metrics)
        # learning between trials, from the measured errors only
        if c.kind == "pid_ilc":
            u_ff = pid_ilc_update(u_ff, log.e_meas, log.ed_meas, dt, c.l_p, c.l_i, c.l_d, c.lookahead, q_filter)
        elif is_ailc:
            theta_prev = np.ascontiguousarray(theta_update(log.theta, q_filter))
    return result

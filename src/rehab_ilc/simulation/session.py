"""A session: K trials of the same exercise, learning between them.

``for k in trials: trial(plant, controller, trajectory) -> log -> metrics -> learn(log)``.
Each trial starts at the desired initial state plus the configured initial-state error.
A trial that diverges stops the session; every completed trial is kept, and the partial one
is kept too (its rows after the stop are NaN) so nothing recorded is lost.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from ..analysis import metric_kernels as S
from ..analysis.metrics import non_increasing, not_increased, reference_theta
from ..control.laws import KIND_CODES, REGRESSORS, SWITCH_CODES, ControllerParams, n_theta
from ..control.learning import ZeroPhaseLowPass
from ..control.registry import get as get_law
from ..control.stability import StabilityReport, check_stability, enforce_stability
from ..core.plant import N_STATE, Plant, Sensors
from ..core.random import pcg64_state
from ..models.actuator import ACTUATOR_CODES, MUSCLE_CODES, N_ACTUATOR_PARAMS, tondu_lopez_gain
from ..models.arm import TwoLinkArm, dynamic_constants
from ..models.contact import lowpass_coefficient
from ..models.patient import N_PATIENT_PARAMS, stiffness_multipliers, voluntary_torque
from ..trajectories import build_trajectory
from .kernel import FORCE_STOP, OK, STATUS_TEXT, Exercise, Learned, TrialOut, colored_noise_into

if TYPE_CHECKING:
    import xarray as xr
    from matplotlib.figure import Figure

    from ..control.learning_kernels import Learning
    from ..io.config import Config
    from ..trajectories import Trajectory
    from .kernel import NoisePlan


def closed(traj: Trajectory) -> bool:
    """Whether the exercise ends as it starts (position and velocity, to 1e-9): a trial is then
    one period of a periodic motion."""
    return bool(np.allclose(traj.q[0], traj.q[-1], atol=1e-9) and np.allclose(traj.qd[0], traj.qd[-1], atol=1e-9))


def q_filter_edges(cfg: Config, traj: Trajectory) -> str:
    """The Q-filter's edge handling for this exercise: ``controller.q_filter_edges``, where
    ``"auto"`` is ``"periodic"`` for a :func:`closed` exercise and ``"gust"`` otherwise."""
    edges = cfg.controller.q_filter_edges
    if edges == "auto":
        return "periodic" if closed(traj) else "gust"
    return edges


def float_tuple(values: Iterable[float]) -> tuple[float, ...]:
    """A homogeneous tuple of floats: what the compiled laws take for small vectors (no
    reference counting in the hot path, unlike arrays)."""
    return tuple(float(v) for v in values)


def controller_params(cfg: Config) -> ControllerParams:
    """The compiled law's parameters from a validated config."""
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
    """The patient impedance vector for one trial (stiffness scaled by this trial's factor), an
    (N_PATIENT_PARAMS,) array: stiffness (N m/rad), damping (N m s/rad), rest posture (rad),
    spasticity gain and threshold."""
    pc = cfg.patient
    k = np.asarray(pc.stiffness, float) * stiffness_factor
    b = 0.05 * k if pc.damping is None else np.asarray(pc.damping, float) * stiffness_factor
    pp = np.zeros(N_PATIENT_PARAMS)
    pp[0:2], pp[2:4], pp[4:6] = k, b, pc.rest_posture
    pp[6], pp[7] = pc.spasticity_gain, pc.spasticity_threshold
    return pp


def plant_params(cfg: Config) -> Plant:
    """The compiled plant's parameters from a validated config (the patient at trial 1's stiffness)."""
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
    section, whose seed differs from member to member of a batch)."""
    nz, c = cfg.noise, cfg.contact
    return (
        float(nz.position_quantum),
        float(nz.velocity_quantum),
        tuple(c.sensor_offset),
        c.sensor_cutoff,
        cfg.simulation.dt,
    )


def sensor_params(cfg: Config) -> Sensors:
    """The compiled sensors' parameters from a validated config: the position (rad) and
    velocity (rad/s) quanta, the force sensor's offset (N) and its low-pass coefficient."""
    return Sensors(
        quantum_q=float(cfg.noise.position_quantum),
        quantum_qd=float(cfg.noise.velocity_quantum),
        force_offset=float_tuple(cfg.contact.sensor_offset),
        force_alpha=float(lowpass_coefficient(cfg.contact.sensor_cutoff, cfg.simulation.dt)),
    )


def desired_force(cfg: Config, t: np.ndarray) -> np.ndarray:
    """F_d(t_i) (N+1, 2), task space (N), on the (N+1,) time grid ``t`` (s):
    ``offset + amplitude sin(2 pi f t + phase)``."""
    im = cfg.impedance
    arg = 2 * math.pi * im.f_d_frequency * t[:, None] + np.asarray(im.f_d_phase)[None, :]
    return np.asarray(im.f_d_offset)[None, :] + np.asarray(im.f_d_amplitude)[None, :] * np.sin(arg)


def repeating_disturbance(cfg: Config, t: np.ndarray) -> np.ndarray:
    """The repeating disturbance torque tau_d(t_i), an (N+1, 2) array (N m) on the (N+1,) time
    grid ``t`` (s): ``offset + amplitude sin(2 pi f t + phase)`` per joint."""
    d = cfg.disturbance
    arg = 2 * math.pi * d.repeating_frequency * t[:, None] + np.asarray(d.repeating_phase)[None, :]
    return np.asarray(d.repeating_offset)[None, :] + np.asarray(d.repeating_amplitude)[None, :] * np.sin(arg)


def nonrepeating_pole(cfg: Config, dt: float) -> float:
    """The pole of the non-repeating disturbance's first-order low-pass sampled at ``dt`` s
    (-1: white noise)."""
    d = cfg.disturbance
    if d.nonrepeating_cutoff is None:
        return -1.0
    return math.exp(-2 * math.pi * d.nonrepeating_cutoff * dt)


def nonrepeating_disturbance(cfg: Config, n: int, dt: float, rng: np.random.Generator) -> np.ndarray:
    """The trial's non-repeating disturbance torque (n, 2) (N m): white noise from ``rng``,
    low-passed to ``disturbance.nonrepeating_cutoff`` at unit variance, times the configured
    standard deviation of each joint (:func:`~rehab_ilc.simulation.kernel.colored_noise_into`,
    the batch kernel's own)."""
    std = np.asarray(cfg.disturbance.nonrepeating_std, dtype=float)
    if not np.any(std > 0):
        return np.zeros((n, 2))
    w = rng.standard_normal((n, 2))
    colored_noise_into(w, nonrepeating_pole(cfg, dt), std[0], std[1])
    return w


@dataclass
class TrialLog:
    """What one trial recorded, per sample (N+1 rows): true state, measurements, commands."""

    x: np.ndarray  # (N+1, 12) true plant state [q, q', q_h, q_h', P]
    qdd: np.ndarray  # (N+1, 2) true q''
    tau_cmd: np.ndarray  # (N+1, 2) the law's torque command
    tau: np.ndarray  # (N+1, 2) torque the actuator delivered
    force: np.ndarray  # (N+1, 2) true contact force on the robot (N)
    force_meas: np.ndarray  # (N+1, 2) measured contact force (N)
    pressure_cmd: np.ndarray  # (N+1, 4) valve commands (bar)
    theta: np.ndarray  # (N+1, m) AILC estimate (m = 0 for other laws)
    q_meas: np.ndarray  # (N+1, 2) measured angles
    qd_meas: np.ndarray  # (N+1, 2) measured velocities
    e_meas: np.ndarray  # (N+1, 2) tracking errors the law used
    ed_meas: np.ndarray
    yielded: np.ndarray  # (N+1,) 1 where the controller yielded to the force limit
    u_ff: np.ndarray  # (N+1, 2) PID-ILC feedforward used in this trial
    stiffness_factor: float = 1.0
    k: int = 0  # trial number, 1-based
    completed: bool = False

    _BUFFERS = TrialOut._fields  # the logs the kernel fills, in its order

    def buffers(self) -> TrialOut:
        """The arrays the kernel fills, as :func:`~rehab_ilc.simulation.kernel.run_trial`'s
        :data:`~rehab_ilc.simulation.kernel.TrialOut`."""
        return TrialOut(*(getattr(self, name) for name in self._BUFFERS))

    def copy(self) -> TrialLog:
        """A copy of the log with its own arrays."""
        values: dict[str, Any] = {f: (v.copy() if isinstance(v, np.ndarray) else v) for f, v in self.__dict__.items()}
        return TrialLog(**values)

    @property
    def q(self) -> np.ndarray:
        """The true joint angles q, an (N+1, 2) array view of ``x``, rad."""
        return self.x[:, 0:2]

    @property
    def qd(self) -> np.ndarray:
        """The true joint velocities q', an (N+1, 2) array view of ``x``, rad/s."""
        return self.x[:, 2:4]

    @property
    def q_h(self) -> np.ndarray:
        """The patient limb's joint angles q_h, an (N+1, 2) array view of ``x``, rad."""
        return self.x[:, 4:6]

    @property
    def pressure(self) -> np.ndarray:
        """The muscles' pressures P, an (N+1, 4) array view of ``x``, bar."""
        return self.x[:, 8:12]

    @classmethod
    def empty(cls, n: int, m: int, u_ff: np.ndarray, stiffness_factor: float, k: int = 0) -> TrialLog:
        """A log of ``n`` samples (N+1) for ``m`` theta estimates, all NaN (``yielded`` zero),
        with a copy of the trial's (n, 2) feedforward ``u_ff`` (N m)."""
        nan = lambda *shape: np.full((n, *shape), np.nan)
        return cls(
            x=nan(N_STATE),
            qdd=nan(2),
            tau_cmd=nan(2),
            tau=nan(2),
            force=nan(2),
            force_meas=nan(2),
            pressure_cmd=nan(4),
            theta=nan(m),
            q_meas=nan(2),
            qd_meas=nan(2),
            e_meas=nan(2),
            ed_meas=nan(2),
            yielded=np.zeros(n),
            u_ff=u_ff.copy(),
            stiffness_factor=stiffness_factor,
            k=k,
        )


@dataclass(frozen=True)
class Recorder:
    """What turns a session's trial summaries into its metrics and events (:attr:`SessionResult.iterations`,
    :attr:`SessionResult.events`): the force limits the events quote (N)."""

    f_yield: float
    f_max: float

    def materialize(self, result: SessionResult, blocks: list[tuple]) -> None:
        """Append the metrics and events of ``blocks`` to ``result``'s own lists, in order. A
        block is trials ``k_first, k_first + 1, ..``: ``(k_first, status, summary, factors)``
        with ``status`` ``[status, i_stop, joint]`` per trial (up to the first whose status is
        -1: not run), ``summary`` their summary vectors
        (:func:`~rehab_ilc.analysis.metric_kernels.trial_summary`), arrays or lists, and
        ``factors`` the session's patient stiffness factor of each trial."""
        for k_first, statuses, summaries, factors in blocks:
            if isinstance(statuses, np.ndarray):  # plain ints and floats: cheaper to index one by one
                statuses, summaries = statuses.tolist(), summaries.tolist()
            for j, (status, i_stop, _) in enumerate(statuses):
                if status < 0:
                    break
                self._trial(result, k_first + j, status, i_stop, summaries[j], factors)

    def _trial(self, result: SessionResult, k: int, status: int, i_stop: int, summary: list, factors) -> None:
        """Trial ``k``'s events and (unless it diverged) metrics into ``result``."""
        cfg, t = result.config, result.trajectory.t  # type: ignore[attr-defined]
        if summary[S.S_YIELD_N] > 0:
            result._events.append(
                {
                    "trial": k,
                    "time": float(t[int(summary[S.S_YIELD_FIRST])]),
                    "event": "force_limit_yield",
                    "samples": int(summary[S.S_YIELD_N]),
                    "max_yield": float(summary[S.S_YIELD_MAX]),
                    "detail": f"measured contact force above {self.f_yield:.3g} N; the controller yielded",
                }
            )
        cut = status == FORCE_STOP
        if cut:
            result._events.append(
                {
                    "trial": k,
                    "time": float(t[i_stop]),
                    "event": "force_limit_stop",
                    "force": float(summary[S.S_F_STOP]),
                    "detail": f"contact force (measured, or the sensor unfiltered) above safety.max_contact_force = "
                    f"{self.f_max:g} N; trial cut",
                }
            )
        elif status != OK:
            return  # diverged: its events, no metrics
        iterations = result._iterations
        metrics: dict[str, Any] = {
            "k": k,
            "rms_error": summary[S.S_RMS_E : S.S_RMS_E + 2],
            "max_error": summary[S.S_MAX_E : S.S_MAX_E + 2],
            "rms_velocity_error": summary[S.S_RMS_ED : S.S_RMS_ED + 2],
            "energy": float(summary[S.S_ENERGY]),
        }
        # W_k <= W_{k-1}: the property the convergence proof (eq. 13) asserts
        metrics["energy_non_increasing"] = not iterations or not_increased(iterations[-1]["energy"], metrics["energy"])
        if cut:
            metrics["cut_at"] = float(t[i_stop])
        if cfg.patient.enabled:
            metrics["rms_contact_force"] = summary[S.S_RMS_F : S.S_RMS_F + 2]
            metrics["max_contact_force"] = summary[S.S_MAX_F : S.S_MAX_F + 2]
            metrics["max_contact_force_norm"] = float(summary[S.S_MAX_F_NORM])
            metrics["rms_impedance_residual"] = summary[S.S_RMS_RES : S.S_RMS_RES + 2]
            metrics["patient_stiffness_factor"] = float(factors[k - 1])
        if cfg.actuator.kind == "pam":
            metrics["max_pressure"] = float(summary[S.S_MAX_P])
        iterations.append(metrics)


@dataclass
class SessionResult:
    """Everything a session produced. ``to_dataset()`` gives the xarray form."""

    config: Config
    trajectory: object
    trials: list[TrialLog] = field(default_factory=list)
    diverged: bool = False
    diverged_at: dict | None = None
    stability: object = None
    desired_force: np.ndarray | None = None
    realtime: dict | None = None  # timing, supervisor and link of a real-time run (rehab_ilc.realtime)
    # why the session ended before it could finish on its own terms (a signal, a crash the
    # result was rebuilt after); None: it ran to its end (or its divergence)
    interrupted: str | None = None
    # the per-trial metrics and events, made from the trials' summary vectors when first read:
    # a batch of thousands of sessions builds no dictionary nobody reads
    _iterations: list[dict] = field(default_factory=list, repr=False)
    _events: list[dict] = field(default_factory=list, repr=False)
    _pending: list[tuple] = field(default_factory=list, repr=False)  # blocks of trials, Recorder.materialize's
    _recorder: Recorder | None = field(default=None, repr=False)

    @property
    def iterations(self) -> list[dict]:
        """One dictionary of metrics per completed (or force-cut) trial, in order: ``k``
        (1-based), ``rms_error`` and ``max_error`` (rad, per joint), ``rms_velocity_error``
        (rad/s), ``energy`` (the composite energy W_k), ``energy_non_increasing``; with a
        patient the contact force (N) and impedance residual (N m) metrics, with muscles
        ``max_pressure`` (bar)."""
        self._materialize()
        return self._iterations

    @iterations.setter
    def iterations(self, value: list[dict]) -> None:
        """Replace the per-trial metrics."""
        self._materialize()
        self._iterations = list(value)

    @property
    def events(self) -> list[dict]:
        """What happened during the session, in order (``force_limit_yield``,
        ``force_limit_stop``, and a real-time run's supervisor and loop events), each a
        dictionary with its ``trial``, ``time`` (s), ``event`` and ``detail``."""
        self._materialize()
        return self._events

    @events.setter
    def events(self, value: list[dict]) -> None:
        """Replace the events."""
        self._materialize()
        self._events = list(value)

    def _materialize(self) -> None:
        if self._pending:
            pending, self._pending = self._pending, []
            assert self._recorder is not None
            self._recorder.materialize(self, pending)

    @property
    def energy_non_increasing(self) -> bool:
        """Whether the composite energy W_k never increased from one trial to the next."""
        return non_increasing([it["energy"] for it in self.iterations])

    def summary(self) -> dict:
        """What ``summary.json`` holds; ``interrupted`` is True (and ``interrupted_reason`` says
        why) when the session did not end on its own terms."""
        return {
            "preset": self.config.preset,
            "config": self.config.to_dict(),
            "diverged": self.diverged,
            "diverged_at": self.diverged_at,
            "energy_non_increasing": self.energy_non_increasing,
            "events": self.events,
            "iterations": self.iterations,
            "interrupted": self.interrupted is not None,
            "interrupted_reason": self.interrupted,
            **({"realtime": self.realtime} if self.realtime is not None else {}),
        }

    def to_dataset(self) -> xr.Dataset:
        """Everything of ``results.nc`` as an xarray Dataset (kept trials' time series on
        ``trial`` x ``time``, per-trial metrics on ``k``)."""
        from ..io.results import session_dataset

        return session_dataset(self)

    @property
    def metrics(self) -> xr.Dataset:
        """Every per-trial metric as an xarray Dataset on ``k`` (trial, 1-based) x ``joint``
        (or ``axis`` for the contact force), SI units in each variable's ``units``:
        ``result.metrics.rms_error.sel(joint=1)``."""
        from ..io.results import metrics_dataset

        return metrics_dataset(self)

    def trial(self, k: int) -> xr.Dataset:
        """The time series of trial ``k`` (1-based, as the CLI counts), named, on ``time`` (s):
        ``q``, ``qd``, ``e`` (rad, rad/s), ``tau`` (N m), ... as an xarray Dataset; KeyError
        when that trial's series was not kept (``simulation.keep_trials``)."""
        from ..io.results import trial_dataset

        return trial_dataset(self, k)

    def plot(self, name: str = "fig6_position_convergence") -> Figure:
        """One of the figures ``rehab-ilc simulate`` writes (``fig5_angles``,
        ``fig6_position_convergence``, ``fig7_velocity_errors``, ``fig8_velocity_convergence``,
        ``energy``; with a patient ``fig11_contact_force``, ``impedance_residual``; with
        muscles ``pressures``) as a :class:`matplotlib.figure.Figure`."""
        from ..analysis.figures import make_figure

        return make_figure(self, name)


def keep_trial(keep: str | int, k: int, iterations: int) -> bool:
    """Whether trial ``k`` (1-based) of ``iterations`` keeps its full log under ``simulation.keep_trials``."""
    if keep == "all":
        return True
    if keep == "none":
        return False
    if k == 1 or k == iterations:
        return True
    return keep != "ends" and k % int(keep) == 0


class Setup:
    """What sessions with equal configuration sections share, computed once per distinct set:
    the trajectory and the signals on its grid, the compiled parameters, the stability check,
    the reference theta, the learning and summary constants (many members of a batch differ
    only in a seed or a patient). Keyed on the JSON of the validated sections that enter each.

    An explicit object, not a hidden module-level cache: :func:`~rehab_ilc.simulation.batch.simulate_batch`
    makes one for its members, a :class:`Member` made alone its own, and a caller who runs many
    sessions may pass one to each. What it holds is never written.
    """

    def __init__(self, max_entries: int = 1024):
        self._store: dict = {}
        self.max_entries = max_entries

    def get(self, kind: str, key: tuple, make: Callable[[], Any]) -> Any:
        """The entry ``kind`` of ``key``, made by ``make()`` the first time."""
        hit = self._store.get((kind, key))
        if hit is None:
            if len(self._store) >= self.max_entries:
                self._store.clear()
            hit = self._store[(kind, key)] = make()
        return hit

    def clear(self) -> None:
        """Drop every entry."""
        self._store.clear()


def _setup_keys(cfg) -> Callable[..., tuple]:
    """``key(*sections)``: the cache key of those sections of ``cfg`` (each serialised once)."""
    json: dict = {}

    def key(*sections) -> tuple:
        for s in sections:
            if s not in json:
                section = getattr(cfg, s)
                json[s] = section.__pydantic_serializer__.to_json(section)
        return tuple(json[s] for s in sections)

    return key


def _exercise(cfg):
    """The trajectory and the signals on its grid: ``(traj, q_d, q_d', q_d'', F_d, tau_rep, tau_vol)``."""
    traj = build_trajectory(cfg.trajectory, cfg.simulation.dt)
    c = cfg.controller
    if (
        c.q_filter_cutoff is not None
        and c.q_filter_edges == "periodic"
        and not np.allclose(traj.q[0], traj.q[-1], atol=1e-9)
    ):
        from ..io.config import ConfigError

        raise ConfigError(
            'controller.q_filter_edges: "periodic" needs a trajectory that ends where it starts '
            f'(q_d(0) = {traj.q[0].tolist()}, q_d(T) = {traj.q[-1].tolist()}); use "auto" or "gust"'
        )
    tau_vol = voluntary_torque(cfg.patient, traj.t) if cfg.patient.enabled else np.zeros((traj.n_samples, 2))
    return (
        traj,
        np.ascontiguousarray(traj.q),
        np.ascontiguousarray(traj.qd),
        np.ascontiguousarray(traj.qdd),
        desired_force(cfg, traj.t),
        repeating_disturbance(cfg, traj.t),
        tau_vol,
    )


class Member:
    """One session's setup, trial inputs and between-trial step: what :func:`simulate` and
    :func:`rehab_ilc.simulation.batch.simulate_batch` share, so that both give the same numbers.
    The arrays shared through its :class:`Setup` are never written."""

    # the learning state and the buffers the learning step writes: None until first used
    _u_ff: np.ndarray | None
    _theta_prev: np.ndarray | None
    u_ff_next: np.ndarray | None
    theta_next: np.ndarray | None

    def __init__(
        self,
        cfg,
        setup: Setup | None = None,
        stability: StabilityReport | None = None,
        derived: dict | None = None,
    ):
        self.cfg = cfg
        self.setup = setup = Setup() if setup is None else setup
        # the stability check of this config when it was made already (a study checks its
        # members up front, on its workers), else made here
        self._stability = stability
        # what follows from the config but not from its seed, made once for sessions alike
        # in all but the seed (a batch's members often are: then only the generator is new);
        # ``derived``: another member's, whose config the caller vouches differs from this one
        # in noise.seed at most (a batch given one config and the values that vary)
        if derived is None:
            seedless = cfg.__pydantic_serializer__.to_json(cfg, exclude={"noise": {"seed"}})
            derived = setup.get("member", (seedless,), self._derived)
        self.derived = derived
        self.__dict__.update(derived)
        enforce_stability(self.report, cfg)  # computed once, enforced (raise or warn) for every session
        sim, pc = cfg.simulation, cfg.patient
        # the generator's state (numpy's default_rng(seed) stream, drawn by the kernels), made
        # when first used (a batch makes its fresh members' at once)
        self._rng: np.ndarray | None = None
        # the patient's trial-to-trial change has its own stream, so that turning it on or off
        # leaves the sensor noise of every trial as it was
        self.factors = (
            self.unit_factors  # shared by the members set up alike, read-only
            if pc.variation == "none" or pc.variation_fraction == 0
            else stiffness_multipliers(
                pc.variation, pc.variation_fraction, sim.iterations, np.random.default_rng([cfg.noise.seed, 1])
            )
        )
        # the learning state, theta_{-1} = 0 and u_0 = 0, allocated when first used (a batch
        # stacks its fresh members' into one block instead)
        self._u_ff = self._theta_prev = None
        # where the learning step writes the next trial's (allocated by the first step that needs it)
        self.u_ff_next = self.theta_next = None
        self.result = SessionResult(
            config=cfg, trajectory=self.traj, stability=self.report, desired_force=self.f_des, _recorder=self.recorder
        )
        self.done = False

    def _derived(self) -> dict:
        """Everything of a Member that its config's sections fix (its seed aside): the
        exercise, the compiled parameters, the stability report, the reference theta, the
        summary and learning constants, shared piecewise through the Setup with members that
        have some sections in common."""
        from .memory import check_memory

        cfg, setup = self.cfg, self.setup
        # before any array of the session is allocated; sessions alike in all but the seed
        # need the same memory against the same budget
        check_memory(cfg)
        _cached = setup.get
        sim = cfg.simulation
        self.dt = dt = sim.dt
        c = cfg.controller
        self._key = key = _setup_keys(cfg)
        self._exercise_key = key("trajectory", "simulation", "controller", "impedance", "disturbance", "patient")
        exercise = _cached("exercise", self._exercise_key, lambda: _exercise(cfg))
        self.traj, self.q_des, self.qd_des, self.qdd_des, self.f_des, self.tau_rep, self.tau_vol = exercise
        self.exercise = exercise  # the cached tuple itself: members with equal sections share it
        traj = self.traj
        self.arm = _cached("arm", key("arm"), cfg.arm_model)
        # computed once per distinct sections, enforced (raise or warn) for every session
        self.report = (
            self._stability
            if self._stability is not None
            else _cached(
                "stability",
                key("arm", "trajectory", "controller", "simulation", "actuator", "patient"),
                lambda: check_stability(cfg, traj, self.arm, mode="off"),
            )
        )
        self.ctrl = _cached(
            "ctrl", key("controller", "impedance", "arm", "safety", "patient"), lambda: controller_params(cfg)
        )
        # each trial replaces only the patient's impedance
        self.plant = _cached(
            "plant", key("arm", "patient", "contact", "actuator", "simulation"), lambda: plant_params(cfg)
        )
        self.sensors = _cached("sensors", sensor_key(cfg), lambda: sensor_params(cfg))
        self.n = traj.n_samples
        self.m = m = n_theta(c.regressor)
        self.q_filter = ZeroPhaseLowPass(c.q_filter_cutoff, c.q_filter_order, dt, q_filter_edges(cfg, traj))
        self.law = get_law(c.kind)
        self.has_theta = self.law.learns == "theta"
        self.shift = int(round(c.learning_shift / dt))
        self.gamma = _cached("gamma", key("controller"), lambda: c.gamma_matrix(m))
        self.theta_ref = (
            _cached(
                "theta_ref",
                key("arm", "trajectory", "controller", "simulation", "disturbance"),
                lambda: reference_theta(self.arm, traj, c.regressor, self.gamma, self.tau_rep),
            )
            if self.has_theta
            else None
        )
        x0 = np.zeros(N_STATE)
        x0[0:2] = traj.q[0] + np.asarray(sim.initial_error)
        x0[2:4] = traj.qd[0] + np.asarray(sim.initial_velocity_error)
        x0[4:8] = x0[0:4]  # the limb starts with the arm, the cuff relaxed
        self.x0 = x0
        im = cfg.impedance
        self.residual_gains = (np.asarray(im.m_d), np.asarray(im.c_d), np.asarray(im.s_d))
        self.unit_factors = np.ones(sim.iterations)  # every trial at the configured stiffness
        self.unit_factors.flags.writeable = False
        self.summary_constants = self._summary_constants()
        self.recorder = Recorder(float(self.ctrl.f_yield), float(self.ctrl.f_max))
        self._learning = self._learning_constants()
        self._noise_plan = self._make_noise_plan()
        self._compiled_exercise = _cached(
            "compiled_exercise",
            self._exercise_key,
            lambda: Exercise(self.q_des, self.qd_des, self.f_des, self.tau_rep, self.tau_vol),
        )
        del self._key  # keys this config's sections: not to be used for another's
        return {k: v for k, v in self.__dict__.items() if k not in ("cfg", "setup", "_stability", "derived")}

    @property
    def u_ff(self) -> np.ndarray:
        """The PID-ILC feedforward u_k (N+1, 2) of the next trial (N m)."""
        if self._u_ff is None:
            self._u_ff = np.zeros((self.n, 2))
        return self._u_ff

    @u_ff.setter
    def u_ff(self, value: np.ndarray | None) -> None:
        """Set the next trial's feedforward, an (N+1, 2) array (N m); None: zeros."""
        self._u_ff = value

    @property
    def theta_prev(self) -> np.ndarray:
        """theta_{k-1} (N+1, m), what the next trial starts from."""
        if self._theta_prev is None:
            self._theta_prev = np.zeros((self.n, self.m))
        return self._theta_prev

    @theta_prev.setter
    def theta_prev(self, value: np.ndarray | None) -> None:
        """Set theta_{k-1}, an (N+1, m) array; None: zeros."""
        self._theta_prev = value

    @property
    def rng(self) -> np.ndarray:
        """The state (:data:`~rehab_ilc.core.random.N_RNG_STATE`,) uint64 of this session's
        random stream, ``np.random.default_rng(noise.seed)``'s, as the next trial draws from it."""
        if self._rng is None:
            self._rng = pcg64_state(self.cfg.noise.seed)
        return self._rng

    @rng.setter
    def rng(self, value: np.ndarray) -> None:
        """Set the stream's state, an (N_RNG_STATE,) uint64 array."""
        self._rng = value

    @property
    def rng_started(self) -> bool:
        """Whether the stream's state exists yet (else it is the seed's, made when first used)."""
        return self._rng is not None

    @property
    def fresh(self) -> bool:
        """No trial has run and nothing has been set: the learning state is all zeros."""
        return self._u_ff is None and self._theta_prev is None

    def trial_inputs(self, k: int) -> tuple[Plant, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The plant and the random inputs of trial ``k``, ``(plant, noise_q, noise_qd, tau_d,
        noise_f)``, drawn by the compiled session step's own :func:`~rehab_ilc.simulation.kernel.draw_inputs`
        (what a simulated device runs on; call once per trial, in order)."""
        from .kernel import TrialDraws, draw_inputs

        n = self.n
        draws = TrialDraws(*(np.empty((n, 2)) for _ in range(4)))
        draw_inputs(self.rng, self.noise_plan(), draws)
        plant = self.plant._replace(patient=float_tuple(patient_params(self.cfg, self.factors[k - 1])))
        return plant, draws.q, draws.qd, self.tau_rep + draws.nonrep, draws.f

    def learning_constants(self) -> Learning:
        """What the learning step (:func:`rehab_ilc.simulation.kernel.trial_end`) needs besides
        the logs, a :data:`~rehab_ilc.control.learning_kernels.Learning` (with the Q-filter for
        this session's trial length)."""
        return self._learning

    def _learning_constants(self):
        """What the learning step (:func:`rehab_ilc.simulation.kernel.trial_end`) needs besides the logs,
        a :data:`~rehab_ilc.control.learning_kernels.Learning` (with the Q-filter for this
        session's trial length)."""
        from ..control.learning_kernels import LEARN_NONE, LEARN_PID_ILC, LEARN_THETA, Learning

        def make():
            c = self.cfg.controller
            law = self.law
            learn = {"feedforward": LEARN_PID_ILC, "theta": LEARN_THETA, "nothing": LEARN_NONE}[law.learns]
            l_p, l_i, l_d = law.gains(c)
            return Learning(
                learn,
                np.asarray(l_p, float),
                np.asarray(l_i, float),
                np.asarray(l_d, float),
                bool(c.lookahead),
                self.shift,
                self.q_filter.compiled(self.n),
            )

        # the trajectory too: with q_filter_edges "auto" the filter's edges follow the exercise
        return self.setup.get("learning", self._key("controller", "simulation", "trajectory"), make)

    def noise_plan(self) -> NoisePlan:
        """The random inputs of each trial (:data:`~rehab_ilc.simulation.kernel.NoisePlan`)."""
        return self._noise_plan

    def _make_noise_plan(self):
        from .kernel import NoisePlan

        cfg = self.cfg
        nz, d, c = cfg.noise, cfg.disturbance, cfg.contact
        std = np.asarray(d.nonrepeating_std, dtype=float)
        use = np.array(
            [nz.position_std > 0, nz.velocity_std > 0, bool(np.any(std > 0)), cfg.patient.enabled and c.sensor_std > 0]
        )
        scale = np.array([nz.position_std, nz.velocity_std, 0.0, c.sensor_std], dtype=float)
        return NoisePlan(use, scale, nonrepeating_pole(cfg, self.dt), std)

    def compiled_exercise(self) -> Exercise:
        """The exercise as the compiled step takes it (an :data:`~rehab_ilc.simulation.kernel.Exercise`
        whose ``tau_dist`` is the repeating disturbance), shared through the Setup."""
        return self._compiled_exercise

    def _summary_constants(self):
        """What :func:`rehab_ilc.analysis.metric_kernels.trial_summary` needs besides the logs:
        a :data:`~rehab_ilc.analysis.metric_kernels.SummaryConstants`."""
        from ..analysis.metric_kernels import SummaryConstants

        cfg = self.cfg

        def make():
            theta_ref = self.theta_ref if self.has_theta else np.zeros((self.n, self.m))
            return SummaryConstants(
                self.q_des,
                self.qd_des,
                self.qdd_des,
                self.f_des,
                np.ascontiguousarray(theta_ref),
                np.ascontiguousarray(np.linalg.inv(self.gamma)),
                self.plant.arm_dyn,
                float_tuple(cfg.controller.kp),
                float_tuple(cfg.arm.lengths),
                *(float_tuple(g) for g in self.residual_gains),
                self.has_theta,
                bool(cfg.patient.enabled),
                cfg.actuator.kind == "pam",
                self.dt,
            )

        # shared by members with the same sections (the batch then stores its arrays once)
        return self.setup.get(
            "summary",
            self._key(
                "trajectory", "simulation", "controller", "impedance", "disturbance", "patient", "arm", "actuator"
            ),
            make,
        )

    def keeps(self, k: int, status: int) -> bool:
        """Whether the result keeps trial ``k``'s full log (as configured, or because it diverged)."""
        return keep_trial(self.cfg.simulation.keep_trials, k, self.cfg.simulation.iterations) or status not in (
            OK,
            FORCE_STOP,
        )

    def record(
        self, k: int, status: int, i_stop: int, j_stop: int, summary: np.ndarray | list[float], defer: bool = False
    ) -> dict | None:
        """Trial ``k``'s outcome from its summary vector
        (:func:`~rehab_ilc.analysis.metric_kernels.trial_summary`, an array or a list of
        floats): the divergence and ``done`` now, its metrics and events into the result
        (built when first read if ``defer``). Returns the trial's metrics; None if it
        diverged (then ``done``) or if ``defer``."""
        traj, result = self.traj, self.result
        if isinstance(summary, np.ndarray):
            summary = summary.tolist()  # plain floats: indexing an array element by element costs more
        result._pending.append((k, [[status, i_stop, j_stop]], [summary], self.factors))
        if status not in (OK, FORCE_STOP):
            result.diverged = True
            result.diverged_at = {
                "trial": k,
                "time": float(traj.t[i_stop]),
                "sample": int(i_stop),
                "joint": int(j_stop) + 1,
                "reason": STATUS_TEXT[status],
            }
            self.done = True
            return None
        if result.trials and result.trials[-1].k == k:
            result.trials[-1].completed = status != FORCE_STOP
        if k == self.cfg.simulation.iterations:
            self.done = True
        return None if defer else result.iterations[-1]

    def record_trials(self, k_first: int, ran: int, status: np.ndarray, summary: np.ndarray) -> None:
        """The ``ran`` trials from ``k_first`` on that ran, none of which diverged or kept its
        log: ``status`` (K, 3) int, ``[status, i_stop, joint]`` per trial (status -1 after
        the last that ran), and ``summary`` (K, N_SUMMARY) their summary vectors. Their metrics
        and events go into the result, built when first read, as :meth:`record` with
        ``defer`` would put them; the arrays are kept, not copied."""
        self.result._pending.append((k_first, status, summary, self.factors))
        if k_first + ran - 1 == self.cfg.simulation.iterations:
            self.done = True

    def finish_trial(
        self,
        k: int,
        log: TrialLog,
        status: int,
        i_stop: int,
        j_stop: int,
        owned: bool = False,
        learn_from: bool = True,
        learn_mask: np.ndarray | None = None,
    ) -> dict | None:
        """Metrics, events and the learning step after trial ``k``; None (and ``done``) if it diverged.

        The result keeps ``log`` only when ``simulation.keep_trials`` keeps trial ``k`` (or the
        trial diverged): as it is if ``owned``, else a copy (``log`` may view reused buffers).
        ``learn_from=False``: metrics only, the next trial runs on what the previous ones taught;
        ``learn_mask`` (N+1,) bool: learn at those samples only, elsewhere the next trial keeps
        the previous one's u_ff / theta (before the Q-filter). Both for the real-time loop's
        samples that could not run on time.
        """
        from ..analysis.metric_kernels import N_SUMMARY
        from ..control.learning_kernels import LEARN_NONE, LEARN_PID_ILC, NO_MASK
        from .kernel import trial_end

        if not self.has_theta:
            log.theta = np.zeros((self.n, 0))
        if self.keeps(k, status):
            self.result.trials.append(log if owned else log.copy())
        lc = self.learning_constants()
        if not learn_from:
            lc = lc._replace(learn=LEARN_NONE)
        if lc.learn != LEARN_NONE and self.u_ff_next is None:
            self.u_ff_next, self.theta_next = np.empty_like(self.u_ff), np.empty_like(self.theta_prev)
        nxt = Learned(
            self.u_ff if self.u_ff_next is None else self.u_ff_next,
            self.theta_prev if self.theta_next is None else self.theta_next,
        )
        mask = NO_MASK if learn_mask is None else np.ascontiguousarray(learn_mask, dtype=np.bool_)
        summary = np.empty(N_SUMMARY)
        # the compiled session step's own between-trial half: metrics, then learning (from the
        # measured errors only; a diverged or cut trial teaches nothing)
        learned = trial_end(
            self.summary_constants,
            lc,
            self.ctrl,
            log.buffers(),
            (status, i_stop),
            Learned(self.u_ff, self.theta_prev),
            mask,
            summary,
            nxt,
        )
        metrics = self.record(k, status, i_stop, j_stop, summary)
        # swap: the next trial reads what was just learned, its buffer takes the next update
        if learned == LEARN_PID_ILC:
            self.u_ff, self.u_ff_next = self.u_ff_next, self.u_ff
        elif learned != LEARN_NONE:
            self.theta_prev, self.theta_next = self.theta_next, self.theta_prev
        return metrics


def simulate(
    cfg: Config,
    progress: Callable[[int, dict | None], None] | None = None,
    stop: Callable[[], bool] | None = None,
) -> SessionResult:
    """Run the session described by a validated :class:`~rehab_ilc.io.config.Config`: a batch
    of one, through the same compiled session step as
    :func:`~rehab_ilc.simulation.batch.simulate_batch`.

    ``progress(k, metrics)`` is called after each trial (metrics None for a diverged one).
    ``stop()`` is asked before each trial: when it returns True the session ends there, and
    the result holds the trials completed (a Ctrl-C of ``rehab-ilc simulate``).
    """
    from .batch import run_members

    mem = Member(cfg)
    run_members([mem], progress=progress, stop=stop)
    return mem.result

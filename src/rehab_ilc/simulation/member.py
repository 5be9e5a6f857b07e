"""One session as the compiled session step runs it: a :class:`Member` holds a configuration's
derived inputs (the exercise, the kernels' parameters, the learning and noise constants, its
generator state) and its :class:`~rehab_ilc.simulation.result.SessionResult`; :class:`Setup`
shares what members with the same sections derive, so that a batch derives it once.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import numpy as np

from ..analysis.metrics import reference_theta
from ..control.laws import n_theta
from ..control.learning import ZeroPhaseLowPass
from ..control.registry import get as get_law
from ..control.stability import StabilityReport, check_stability, enforce_stability
from ..core.plant import N_STATE, Plant
from ..models.patient import stiffness_multipliers, voluntary_torque
from ..numerics.random import pcg64_state
from ..trajectories import build_trajectory
from .build import (
    controller_params,
    desired_force,
    float_tuple,
    nonrepeating_pole,
    patient_params,
    plant_params,
    q_filter_edges,
    repeating_disturbance,
    sensor_key,
    sensor_params,
)
from .kernel import FORCE_STOP, OK, STATUS_TEXT, ExerciseSignals, Learned
from .result import MetricsRecorder, SessionResult, TrialLog, keep_trial

if TYPE_CHECKING:
    from ..control.learning_kernels import Learning
    from .kernel import NoisePlan


class Setup:
    """What sessions with equal configuration sections share, computed once per distinct set:
    the trajectory and the signals on its grid, the compiled parameters, the stability check,
    the reference theta, the learning and summary constants (many members of a batch differ
    only in a seed or a patient). Keyed on the JSON of the validated sections that enter each.

    An explicit object, not a hidden module-level cache: :func:`~rehab_ilc.simulation.batch.simulate_batch`
    makes one for its members, a :class:`Member` made alone its own, and a caller who runs many
    sessions may pass one to each. What it holds is never written.

    Parameters
    ----------
    max_entries : int, optional
        The most entries held: when full, every entry is dropped before the next is made.
    """

    def __init__(self, max_entries: int = 1024):
        self._store: dict = {}
        self.max_entries = max_entries

    def get(self, kind: str, key: tuple, make: Callable[[], Any]) -> Any:
        """The entry ``kind`` of ``key``, made by ``make()`` the first time.

        Parameters
        ----------
        kind : str
            What the entry is (``"exercise"``, ``"plant"``, ...).
        key : tuple
            The cache key, from the validated sections that enter the entry.
        make : callable
            ``make()`` builds the entry when it is not held.

        Returns
        -------
        object
            The entry, shared with every caller of the same ``kind`` and ``key``.
        """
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
    The arrays shared through its :class:`Setup` are never written.

    Parameters
    ----------
    cfg : Config
        The validated configuration of the session.
    setup : Setup, optional
        What members with equal sections share (default: a Setup of this member's own).
    stability : StabilityReport, optional
        The stability check of ``cfg`` when it was made already (a study checks its members up
        front, on its workers); default: made here, once per distinct set of sections.
    derived : dict, optional
        Another member's ``derived``, whose config the caller vouches differs from ``cfg`` in
        ``noise.seed`` at most (a batch given one config and the values that vary); default:
        derived from ``cfg``, through ``setup``.

    Raises
    ------
    ConfigError
        The session's time series would not fit in the memory budget, or
        ``controller.q_filter_edges`` is ``"periodic"`` for a trajectory that does not end where
        it starts.
    StabilityError
        The gains fail the stability check and ``simulation.stability_check`` is ``"error"``.
    """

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
        self.recorder = MetricsRecorder(float(self.ctrl.f_yield), float(self.ctrl.f_max))
        self._learning = self._learning_constants()
        self._noise_plan = self._make_noise_plan()
        self._compiled_exercise = _cached(
            "compiled_exercise",
            self._exercise_key,
            lambda: ExerciseSignals(self.q_des, self.qd_des, self.f_des, self.tau_rep, self.tau_vol),
        )
        del self._key  # keys this config's sections: not to be used for another's
        return {k: v for k, v in self.__dict__.items() if k not in ("cfg", "setup", "_stability", "derived")}

    @property
    def u_ff(self) -> np.ndarray:
        """The PID-ILC feedforward u_k of the next trial.

        Returns
        -------
        numpy.ndarray
            (N+1, 2) u_k (N m); zeros before any trial taught it.
        """
        if self._u_ff is None:
            self._u_ff = np.zeros((self.n, 2))
        return self._u_ff

    @u_ff.setter
    def u_ff(self, value: np.ndarray | None) -> None:
        """Set the next trial's feedforward.

        Parameters
        ----------
        value : numpy.ndarray or None
            (N+1, 2) u_k (N m); None: zeros.
        """
        self._u_ff = value

    @property
    def theta_prev(self) -> np.ndarray:
        """theta_{k-1}, what the next trial starts from.

        Returns
        -------
        numpy.ndarray
            (N+1, m) theta_{k-1}; zeros before any trial taught it.
        """
        if self._theta_prev is None:
            self._theta_prev = np.zeros((self.n, self.m))
        return self._theta_prev

    @theta_prev.setter
    def theta_prev(self, value: np.ndarray | None) -> None:
        """Set theta_{k-1}.

        Parameters
        ----------
        value : numpy.ndarray or None
            (N+1, m) theta_{k-1}; None: zeros.
        """
        self._theta_prev = value

    @property
    def rng(self) -> np.ndarray:
        """The state of this session's random stream, ``np.random.default_rng(noise.seed)``'s, as
        the next trial draws from it.

        Returns
        -------
        numpy.ndarray
            (:data:`~rehab_ilc.numerics.random.N_RNG_STATE`,) uint64 generator state, advanced in
            place by the draws.
        """
        if self._rng is None:
            self._rng = pcg64_state(self.cfg.noise.seed)
        return self._rng

    @rng.setter
    def rng(self, value: np.ndarray) -> None:
        """Set the stream's state.

        Parameters
        ----------
        value : numpy.ndarray
            (N_RNG_STATE,) uint64 generator state.
        """
        self._rng = value

    @property
    def rng_started(self) -> bool:
        """Whether the stream's state exists yet (else it is the seed's, made when first used).

        Returns
        -------
        bool
            True once the state was made or set.
        """
        return self._rng is not None

    @property
    def fresh(self) -> bool:
        """No trial has run and nothing has been set: the learning state is all zeros.

        Returns
        -------
        bool
            True while neither u_ff nor theta_{k-1} exists yet.
        """
        return self._u_ff is None and self._theta_prev is None

    def trial_inputs(self, k: int) -> tuple[Plant, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The plant and the random inputs of a trial, drawn by the compiled session step's own
        :func:`~rehab_ilc.simulation.kernel.draw_inputs` (what a simulated device runs on; call
        once per trial, in order: each call advances the random stream).

        Parameters
        ----------
        k : int
            The trial, 1-based (it sets the patient's stiffness factor).

        Returns
        -------
        tuple
            ``(plant, noise_q, noise_qd, tau_d, noise_f)``: the :class:`~rehab_ilc.core.plant.Plant`
            with this trial's patient, the (N+1, 2) angle (rad) and velocity (rad/s) sensor
            noise, the disturbance torque (repeating plus non-repeating, N m) and the force
            sensor's noise (N).
        """
        from .kernel import TrialDraws, draw_inputs

        n = self.n
        draws = TrialDraws(*(np.empty((n, 2)) for _ in range(4)))
        draw_inputs(self.rng, self.noise_plan(), draws)
        plant = self.plant._replace(patient=float_tuple(patient_params(self.cfg, self.factors[k - 1])))
        return plant, draws.q, draws.qd, self.tau_rep + draws.nonrep, draws.f

    def learning_constants(self) -> Learning:
        """What the learning step (:func:`rehab_ilc.simulation.kernel.trial_end`) needs besides
        the logs.

        Returns
        -------
        Learning
            A :data:`~rehab_ilc.control.learning_kernels.Learning` (with the Q-filter for this
            session's trial length), shared through the Setup.
        """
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
        """The random inputs of each trial.

        Returns
        -------
        NoisePlan
            A :data:`~rehab_ilc.simulation.kernel.NoisePlan`: which channels are on and their
            scales.
        """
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

    def compiled_exercise(self) -> ExerciseSignals:
        """The exercise as the compiled step takes it, shared through the Setup.

        Returns
        -------
        ExerciseSignals
            An :data:`~rehab_ilc.simulation.kernel.ExerciseSignals` whose ``tau_dist`` is the
            repeating disturbance.
        """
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
        """Whether the result keeps trial ``k``'s full log (as configured, or because it diverged).

        Parameters
        ----------
        k : int
            The trial, 1-based.
        status : int
            The trial's status (:data:`~rehab_ilc.simulation.kernel.OK`, ``FORCE_STOP``, or a
            divergence).

        Returns
        -------
        bool
            True when ``simulation.keep_trials`` keeps trial ``k`` or the trial diverged.
        """
        return keep_trial(self.cfg.simulation.keep_trials, k, self.cfg.simulation.iterations) or status not in (
            OK,
            FORCE_STOP,
        )

    def record(
        self, k: int, status: int, i_stop: int, j_stop: int, summary: np.ndarray | list[float], defer: bool = False
    ) -> dict | None:
        """Trial ``k``'s outcome from its summary vector: the divergence and ``done`` now, its
        metrics and events into the result.

        Parameters
        ----------
        k : int
            The trial, 1-based.
        status : int
            The trial's status (:data:`~rehab_ilc.simulation.kernel.STATUS_TEXT` names them).
        i_stop : int
            The sample the trial stopped at (its last for a trial that ran to its end).
        j_stop : int
            The joint (0-based) that diverged, -1 for none.
        summary : numpy.ndarray or list of float
            (N_SUMMARY,) the trial's summary vector
            (:func:`~rehab_ilc.analysis.metric_kernels.trial_summary`).
        defer : bool, optional
            Build the metrics and events when first read instead of now.

        Returns
        -------
        dict or None
            The trial's metrics; None if it diverged (then ``done``) or if ``defer``.
        """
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
        """The trials of a block that ran, none of which diverged or kept its log. Their metrics
        and events go into the result, built when first read, as :meth:`record` with ``defer``
        would put them; the arrays are kept, not copied.

        Parameters
        ----------
        k_first : int
            The block's first trial, 1-based.
        ran : int
            How many trials from ``k_first`` on ran.
        status : numpy.ndarray
            (K, 3) int, ``[status, i_stop, joint]`` per trial (status -1 after the last that ran).
        summary : numpy.ndarray
            (K, N_SUMMARY) the trials' summary vectors.
        """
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
        trial diverged). ``learn_from`` and ``learn_mask`` are for the real-time loop's samples
        that could not run on time.

        Parameters
        ----------
        k : int
            The trial, 1-based.
        log : TrialLog
            What the trial recorded.
        status : int
            The trial's status (:data:`~rehab_ilc.simulation.kernel.STATUS_TEXT` names them).
        i_stop : int
            The sample the trial stopped at (its last for a trial that ran to its end).
        j_stop : int
            The joint (0-based) that diverged, -1 for none.
        owned : bool, optional
            The result may keep ``log`` as it is; else it keeps a copy (``log`` may view reused
            buffers).
        learn_from : bool, optional
            False: metrics only, the next trial runs on what the previous ones taught.
        learn_mask : numpy.ndarray, optional
            (N+1,) bool: learn at those samples only, elsewhere the next trial keeps the previous
            one's u_ff / theta (before the Q-filter). Default: learn at every sample.

        Returns
        -------
        dict or None
            The trial's metrics; None if it diverged.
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

"""What a session produced: each kept trial's time series (:class:`TrialLog`), the per-trial
metrics and events made from the kernel's trial summaries (:class:`MetricsRecorder`), and the
:class:`SessionResult` that holds them, with its xarray views and figures.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from ..analysis import metric_kernels
from ..analysis.metrics import non_increasing, not_increased
from ..core.plant import N_STATE
from .kernel import FORCE_STOP, OK, TrialOut

if TYPE_CHECKING:
    import xarray as xr
    from matplotlib.figure import Figure

    from ..io.config import Config
    from ..trajectories import Trajectory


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
        :data:`~rehab_ilc.simulation.kernel.TrialOut`.

        Returns
        -------
        TrialOut
            This log's own arrays (not copies), in the kernel's order; ``u_ff`` is not among them.
        """
        return TrialOut(*(getattr(self, name) for name in self._BUFFERS))

    def copy(self) -> TrialLog:
        """A copy of the log with its own arrays.

        Returns
        -------
        TrialLog
            The copy; its arrays share no memory with this log's.
        """
        values: dict[str, Any] = {f: (v.copy() if isinstance(v, np.ndarray) else v) for f, v in self.__dict__.items()}
        return TrialLog(**values)

    @property
    def q(self) -> np.ndarray:
        """The true joint angles q, a view of ``x``.

        Returns
        -------
        numpy.ndarray
            (N+1, 2) q (rad).
        """
        return self.x[:, 0:2]

    @property
    def qd(self) -> np.ndarray:
        """The true joint velocities q', a view of ``x``.

        Returns
        -------
        numpy.ndarray
            (N+1, 2) q' (rad/s).
        """
        return self.x[:, 2:4]

    @property
    def q_h(self) -> np.ndarray:
        """The patient limb's joint angles q_h, a view of ``x``.

        Returns
        -------
        numpy.ndarray
            (N+1, 2) q_h (rad).
        """
        return self.x[:, 4:6]

    @property
    def pressure(self) -> np.ndarray:
        """The muscles' pressures P, a view of ``x``.

        Returns
        -------
        numpy.ndarray
            (N+1, 4) P (bar).
        """
        return self.x[:, 8:12]

    @classmethod
    def empty(cls, n: int, m: int, u_ff: np.ndarray, stiffness_factor: float, k: int = 0) -> TrialLog:
        """A log all NaN (``yielded`` zero), with a copy of the trial's feedforward.

        Parameters
        ----------
        n : int
            The number of samples (N+1).
        m : int
            The number of theta estimates (0 for a law without theta).
        u_ff : numpy.ndarray
            (n, 2) the feedforward the trial runs on (N m); the log holds a copy.
        stiffness_factor : float
            The trial's multiplier of the patient's stiffness.
        k : int, optional
            The trial number, 1-based (0: unnumbered).

        Returns
        -------
        TrialLog
            The blank log, not completed.
        """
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
class MetricsRecorder:
    """What turns a session's trial summaries into its metrics and events (:attr:`SessionResult.iterations`,
    :attr:`SessionResult.events`): the force limits the events quote (N)."""

    f_yield: float
    f_max: float

    def materialize(self, result: SessionResult, blocks: list[tuple]) -> None:
        """Append the metrics and events of ``blocks`` to ``result``'s own lists, in order.

        Parameters
        ----------
        result : SessionResult
            The session whose metrics and events receive the trials'.
        blocks : list of tuple
            Blocks of trials ``k_first, k_first + 1, ..``, each ``(k_first, status, summary,
            factors)``: ``status`` ``[status, i_stop, joint]`` per trial (up to the first whose
            status is -1: not run), ``summary`` their summary vectors
            (:func:`~rehab_ilc.analysis.metric_kernels.trial_summary`), arrays or lists, and
            ``factors`` the session's patient stiffness factor of each trial.
        """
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
        if summary[metric_kernels.S_YIELD_N] > 0:
            result._events.append(
                {
                    "trial": k,
                    "time": float(t[int(summary[metric_kernels.S_YIELD_FIRST])]),
                    "event": "force_limit_yield",
                    "samples": int(summary[metric_kernels.S_YIELD_N]),
                    "max_yield": float(summary[metric_kernels.S_YIELD_MAX]),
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
                    "force": float(summary[metric_kernels.S_F_STOP]),
                    "detail": f"contact force (measured, or the sensor unfiltered) above safety.max_contact_force = "
                    f"{self.f_max:g} N; trial cut",
                }
            )
        elif status != OK:
            return  # diverged: its events, no metrics
        iterations = result._iterations
        metrics: dict[str, Any] = {
            "k": k,
            "rms_error": summary[metric_kernels.S_RMS_E : metric_kernels.S_RMS_E + 2],
            "max_error": summary[metric_kernels.S_MAX_E : metric_kernels.S_MAX_E + 2],
            "rms_velocity_error": summary[metric_kernels.S_RMS_ED : metric_kernels.S_RMS_ED + 2],
            "energy": float(summary[metric_kernels.S_ENERGY]),
        }
        # W_k <= W_{k-1}: the property the convergence proof (eq. 13) asserts
        metrics["energy_non_increasing"] = not iterations or not_increased(iterations[-1]["energy"], metrics["energy"])
        if cut:
            metrics["cut_at"] = float(t[i_stop])
        if cfg.patient.enabled:
            metrics["rms_contact_force"] = summary[metric_kernels.S_RMS_F : metric_kernels.S_RMS_F + 2]
            metrics["max_contact_force"] = summary[metric_kernels.S_MAX_F : metric_kernels.S_MAX_F + 2]
            metrics["max_contact_force_norm"] = float(summary[metric_kernels.S_MAX_F_NORM])
            metrics["rms_impedance_residual"] = summary[metric_kernels.S_RMS_RES : metric_kernels.S_RMS_RES + 2]
            metrics["patient_stiffness_factor"] = float(factors[k - 1])
        if cfg.actuator.kind == "pam":
            metrics["max_pressure"] = float(summary[metric_kernels.S_MAX_P])
        iterations.append(metrics)


@dataclass
class SessionResult:
    """Everything a session produced. ``to_dataset()`` gives the xarray form."""

    config: Config
    trajectory: Trajectory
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
    _pending: list[tuple] = field(default_factory=list, repr=False)  # blocks of trials, MetricsRecorder.materialize's
    _recorder: MetricsRecorder | None = field(default=None, repr=False)

    @property
    def iterations(self) -> list[dict]:
        """One dictionary of metrics per completed (or force-cut) trial, in order.

        Returns
        -------
        list of dict
            Per trial ``k`` (1-based), ``rms_error`` and ``max_error`` (rad, per joint),
            ``rms_velocity_error`` (rad/s), ``energy`` (the composite energy W_k),
            ``energy_non_increasing``; with a patient the contact force (N) and impedance
            residual (N m) metrics, with muscles ``max_pressure`` (bar). The list itself, not a copy.
        """
        self._materialize()
        return self._iterations

    @iterations.setter
    def iterations(self, value: list[dict]) -> None:
        """Replace the per-trial metrics.

        Parameters
        ----------
        value : list of dict
            The metrics, one dictionary per trial (copied into a new list).
        """
        self._materialize()
        self._iterations = list(value)

    @property
    def events(self) -> list[dict]:
        """What happened during the session, in order.

        Returns
        -------
        list of dict
            The events (``force_limit_yield``, ``force_limit_stop``, and a real-time run's
            supervisor and loop events), each a dictionary with its ``trial``, ``time`` (s),
            ``event`` and ``detail``.
        """
        self._materialize()
        return self._events

    @events.setter
    def events(self, value: list[dict]) -> None:
        """Replace the events.

        Parameters
        ----------
        value : list of dict
            The events, in order (copied into a new list).
        """
        self._materialize()
        self._events = list(value)

    def _materialize(self) -> None:
        if self._pending:
            pending, self._pending = self._pending, []
            assert self._recorder is not None
            self._recorder.materialize(self, pending)

    @property
    def energy_non_increasing(self) -> bool:
        """Whether the composite energy W_k never increased from one trial to the next.

        Returns
        -------
        bool
            True when W_k <= W_{k-1} (to a relative 1e-9) over every pair of successive trials
            with metrics.
        """
        return non_increasing([it["energy"] for it in self.iterations])

    def summary(self) -> dict:
        """What ``summary.json`` holds.

        Returns
        -------
        dict
            The preset, the config, the divergence record, ``energy_non_increasing``, the
            events and the per-trial metrics; ``interrupted`` is True (and
            ``interrupted_reason`` says why) when the session did not end on its own terms;
            ``realtime`` for a real-time run.
        """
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
        """Everything of ``results.nc`` as an xarray Dataset.

        Returns
        -------
        xarray.Dataset
            The kept trials' time series on ``trial`` x ``time``, the per-trial metrics on ``k``
            (:func:`~rehab_ilc.simulation.datasets.session_dataset`).
        """
        from .datasets import session_dataset

        return session_dataset(self)

    @property
    def metrics(self) -> xr.Dataset:
        """Every per-trial metric as an xarray Dataset: ``result.metrics.rms_error.sel(joint=1)``.

        Returns
        -------
        xarray.Dataset
            The metrics on ``k`` (trial, 1-based) x ``joint`` (or ``axis`` for the contact
            force), SI units in each variable's ``units``.
        """
        from .datasets import metrics_dataset

        return metrics_dataset(self)

    def trial(self, k: int) -> xr.Dataset:
        """The time series of one trial, named, as an xarray Dataset.

        Parameters
        ----------
        k : int
            The trial, 1-based (as the CLI counts).

        Returns
        -------
        xarray.Dataset
            The trial's series on ``time`` (s): ``q``, ``qd``, ``e`` (rad, rad/s), ``tau``
            (N m), ...

        Raises
        ------
        KeyError
            The session did not run trial ``k``, or that trial's series was not kept
            (``simulation.keep_trials``).
        """
        from .datasets import trial_dataset

        return trial_dataset(self, k)

    def plot(self, name: str = "fig6_position_convergence") -> Figure:
        """One of the figures ``rehab-ilc simulate`` writes, as a :class:`matplotlib.figure.Figure`.

        Parameters
        ----------
        name : str, optional
            The figure: ``fig5_angles``, ``fig6_position_convergence``, ``fig7_velocity_errors``,
            ``fig8_velocity_convergence``, ``energy``; with a patient ``fig11_contact_force``,
            ``impedance_residual``; with muscles ``pressures``.

        Returns
        -------
        matplotlib.figure.Figure
            The figure.

        Raises
        ------
        ValueError
            ``name`` is unknown or not available for this result.
        """
        from ..analysis.figures import make_figure

        return make_figure(self, name)


def keep_trial(keep: str | int, k: int, iterations: int) -> bool:
    """Whether trial ``k`` (1-based) of ``iterations`` keeps its full log under ``simulation.keep_trials``.

    Parameters
    ----------
    keep : str or int
        ``simulation.keep_trials``: ``"all"``, ``"none"``, ``"ends"`` (the first and the last
        trial) or an integer j (every j-th trial, plus the first and the last).
    k : int
        The trial, 1-based.
    iterations : int
        The number of trials of the session.

    Returns
    -------
    bool
        True when the trial's full log is kept.
    """
    if keep == "all":
        return True
    if keep == "none":
        return False
    if k == 1 or k == iterations:
        return True
    return keep != "ends" and k % int(keep) == 0

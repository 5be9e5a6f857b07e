"""Desired joint trajectories on the control grid: q_d, q_d', q_d''.

The grid is ``t_i = i dt, i = 0..N, N = round(duration / dt)`` (docs/decisions.md, discrete-time
conventions). Every builder returns a :class:`Trajectory` with analytic derivatives (no
numerical differentiation), in radians, rad/s and rad/s^2.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from numpy.typing import ArrayLike

    from .io.config import TrajectoryConfig


@dataclass(frozen=True)
class Trajectory:
    """Sampled desired motion. Arrays are (N+1, 2); ``t`` is (N+1,) in seconds."""

    t: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    qdd: np.ndarray

    @property
    def n_samples(self) -> int:
        """The number of samples N+1 on the grid.

        Returns
        -------
        int
            N+1, the length of ``t``.
        """
        return self.t.shape[0]


def time_grid(duration: float, dt: float) -> np.ndarray:
    """``t_i = i dt`` for ``i = 0..round(duration/dt)``.

    Parameters
    ----------
    duration : float
        The exercise's duration (s), > 0.
    dt : float
        The control period (s), > 0.

    Returns
    -------
    numpy.ndarray
        (N+1,) times (s), ``N = round(duration/dt)``.

    Raises
    ------
    ValueError
        ``dt`` or ``duration`` is not a finite number > 0, or the grid spans fewer than 2
        control periods.
    """
    if not (dt > 0 and math.isfinite(dt)):
        raise ValueError(f"simulation.dt: must be > 0 (s), got {dt!r}")
    if not (duration > 0 and math.isfinite(duration)):
        raise ValueError(f"trajectory.duration: must be > 0 (s), got {duration!r}")
    n = int(round(duration / dt))
    if n < 2:
        raise ValueError(f"trajectory.duration: must span at least 2 control periods, got {duration} s at dt={dt} s")
    return np.arange(n + 1) * dt


def paper_sinusoid(
    t: np.ndarray,
    amplitude: ArrayLike = (1.0, 1.0),
    frequency: float = 1.0,
    phase: ArrayLike = (0.0, math.pi / 2),
    offset: ArrayLike = (0.0, 0.0),
) -> Trajectory:
    """``q_j = offset_j + amplitude_j sin(2 pi f t + phase_j)``.

    The defaults are the paper's section 4: ``q1 = sin(2 pi t)``, ``q2 = cos(2 pi t)``.

    Parameters
    ----------
    t : numpy.ndarray
        (N+1,) time grid (s), e.g. :func:`time_grid`.
    amplitude : array-like, optional
        (2,) amplitude per joint (rad).
    frequency : float, optional
        f (Hz).
    phase : array-like, optional
        (2,) phase per joint (rad).
    offset : array-like, optional
        (2,) offset per joint (rad).

    Returns
    -------
    Trajectory
        q_d, q_d', q_d'' on ``t`` (rad, rad/s, rad/s^2), each (N+1, 2).
    """
    a = np.asarray(amplitude, float)[None, :]
    ph = np.asarray(phase, float)[None, :]
    off = np.asarray(offset, float)[None, :]
    w = 2.0 * math.pi * float(frequency)
    arg = w * t[:, None] + ph
    return Trajectory(t=t, q=off + a * np.sin(arg), qd=a * w * np.cos(arg), qdd=-a * w * w * np.sin(arg))


def minimum_jerk(t: np.ndarray, start: ArrayLike, goal: ArrayLike, duration: float) -> Trajectory:
    """Point-to-point reach from ``start`` to ``goal`` in ``duration`` s (Flash & Hogan 1985).

    ``q = start + (goal - start)(10 s^3 - 15 s^4 + 6 s^5)``, ``s = t/duration`` clipped to [0, 1];
    rest at both ends, the shape of a healthy human reach.

    Parameters
    ----------
    t : numpy.ndarray
        (N+1,) time grid (s), e.g. :func:`time_grid`.
    start : array-like
        (2,) joint angles at the start (rad).
    goal : array-like
        (2,) joint angles at the goal (rad).
    duration : float
        The reach's duration (s); the motion rests at ``goal`` after it.

    Returns
    -------
    Trajectory
        q_d, q_d', q_d'' on ``t`` (rad, rad/s, rad/s^2), each (N+1, 2).
    """
    q0 = np.asarray(start, float)[None, :]
    d = np.asarray(goal, float)[None, :] - q0
    s = np.clip(t / float(duration), 0.0, 1.0)[:, None]
    inside = ((t >= 0) & (t <= duration))[:, None]
    pos = 10 * s**3 - 15 * s**4 + 6 * s**5
    vel = (30 * s**2 - 60 * s**3 + 30 * s**4) / duration * inside
    acc = (60 * s - 180 * s**2 + 120 * s**3) / duration**2 * inside
    return Trajectory(t=t, q=q0 + d * pos, qd=d * vel, qdd=d * acc)


def periodic_spline(t: np.ndarray, via_points: ArrayLike | None, duration: float) -> Trajectory:
    """Periodic cubic spline through ``via_points``, equally spaced over ``duration``.

    The path closes on itself (the first point is reached again at ``t = duration``) with
    continuous velocity and acceleration, so repeated trials join smoothly.

    Parameters
    ----------
    t : numpy.ndarray
        (N+1,) time grid (s), e.g. :func:`time_grid`.
    via_points : array-like or None
        (K, 2) joint angles (rad) the path passes through, K >= 2, the first at ``t = 0``.
    duration : float
        The period (s).

    Returns
    -------
    Trajectory
        q_d, q_d', q_d'' on ``t`` (rad, rad/s, rad/s^2), each (N+1, 2).

    Raises
    ------
    ValueError
        ``via_points`` is None or not at least 2 points of two angles.
    """
    from scipy.interpolate import CubicSpline

    pts = np.asarray(via_points, float)
    if pts.ndim != 2 or pts.shape[1] != 2 or pts.shape[0] < 2:
        raise ValueError(f"trajectory.via_points: expected at least 2 points [[q1, q2], ...], got shape {pts.shape}")
    knots = np.linspace(0.0, duration, pts.shape[0] + 1)
    spline = CubicSpline(knots, np.vstack([pts, pts[:1]]), bc_type="periodic")
    return Trajectory(t=t, q=spline(t), qd=spline(t, 1), qdd=spline(t, 2))


def build_trajectory(cfg: TrajectoryConfig, dt: float) -> Trajectory:
    """Trajectory from a validated ``TrajectoryConfig`` on the grid of control period ``dt``.

    Parameters
    ----------
    cfg : TrajectoryConfig
        The ``[trajectory]`` section: ``kind`` (``"paper_sinusoid"``, ``"minimum_jerk"`` or
        ``"periodic_spline"``), ``duration`` and the kind's own keys.
    dt : float
        The control period (s).

    Returns
    -------
    Trajectory
        q_d, q_d', q_d'' (rad, rad/s, rad/s^2), each (N+1, 2), on the :func:`time_grid` of
        ``cfg.duration`` and ``dt``.

    Raises
    ------
    ValueError
        An unknown ``kind``, or a grid or via points :func:`time_grid` or
        :func:`periodic_spline` rejects.
    """
    t = time_grid(cfg.duration, dt)
    if cfg.kind == "paper_sinusoid":
        return paper_sinusoid(t, cfg.amplitude, cfg.frequency, cfg.phase, cfg.offset)
    if cfg.kind == "minimum_jerk":
        return minimum_jerk(t, cfg.start, cfg.goal, cfg.duration)
    if cfg.kind == "periodic_spline":
        return periodic_spline(t, cfg.via_points, cfg.duration)
    raise ValueError(f"trajectory.kind: unknown {cfg.kind!r}")


def quintic(
    p0: ArrayLike, v0: ArrayLike, a0: ArrayLike, p1: ArrayLike, v1: ArrayLike, a1: ArrayLike, T: float
) -> Callable[[float], np.ndarray]:
    """``ref(t) -> (3, 2)`` array of position, velocity, acceleration of the quintic that goes from
    (p0, v0, a0) at t = 0 to (p1, v1, a1) at t = T, per joint (held at the ends outside [0, T]).

    Parameters
    ----------
    p0 : float or array-like
        Position at t = 0, a scalar or (2,) (rad).
    v0 : float or array-like
        Velocity at t = 0, a scalar or (2,) (rad/s).
    a0 : float or array-like
        Acceleration at t = 0, a scalar or (2,) (rad/s^2).
    p1 : float or array-like
        Position at t = T, a scalar or (2,) (rad).
    v1 : float or array-like
        Velocity at t = T, a scalar or (2,) (rad/s).
    a1 : float or array-like
        Acceleration at t = T, a scalar or (2,) (rad/s^2).
    T : float
        The duration (s).

    Returns
    -------
    callable
        ``ref(t)``, ``t`` in s: the (3, 2) array of rows position, velocity, acceleration,
        columns the joints; the array ``ref`` returns is reused from call to call.
    """
    p0, v0, a0, p1, v1, a1 = (np.broadcast_to(np.asarray(v, float), (2,)).copy() for v in (p0, v0, a0, p1, v1, a1))
    A = np.array([[T**3, T**4, T**5], [3 * T**2, 4 * T**3, 5 * T**4], [6 * T, 12 * T**2, 20 * T**3]])
    rhs = np.stack([p1 - p0 - v0 * T - 0.5 * a0 * T**2, v1 - v0 - a0 * T, a1 - a0])
    c3, c4, c5 = np.linalg.solve(A, rhs)
    out = np.zeros((3, 2))
    # plain floats per joint, Horner: called every cycle of a hold, where a dozen numpy
    # operations on 2-vectors would cost more than the control law
    coef = [tuple(float(v[j]) for v in (p0, v0, 0.5 * a0, c3, c4, c5)) for j in range(2)]

    def ref(t):
        t = min(max(t, 0.0), T)
        for j in range(2):
            e0, e1, e2, e3, e4, e5 = coef[j]
            out[0, j] = e0 + t * (e1 + t * (e2 + t * (e3 + t * (e4 + t * e5))))
            out[1, j] = e1 + t * (2.0 * e2 + t * (3.0 * e3 + t * (4.0 * e4 + t * 5.0 * e5)))
            out[2, j] = 2.0 * e2 + t * (6.0 * e3 + t * (12.0 * e4 + t * 20.0 * e5))
        return out

    return ref

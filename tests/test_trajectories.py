import numpy as np
import pytest

from rehab_ilc.io.config import TrajectoryConfig
from rehab_ilc.trajectories import build_trajectory, minimum_jerk, paper_sinusoid, periodic_spline, time_grid


def fd(x, dt):
    return np.gradient(x, dt, axis=0, edge_order=2)


def test_grid_convention():
    t = time_grid(1.0, 1e-4)
    assert t.shape == (10001,) and t[-1] == pytest.approx(1.0)


def test_paper_sinusoid_is_the_paper():
    tr = build_trajectory(TrajectoryConfig(), 1e-3)
    np.testing.assert_allclose(tr.q[:, 0], np.sin(2 * np.pi * tr.t), atol=1e-12)
    np.testing.assert_allclose(tr.q[:, 1], np.cos(2 * np.pi * tr.t), atol=1e-12)
    np.testing.assert_allclose([*tr.q[0], *tr.qd[0]], [0, 1, 2 * np.pi, 0], atol=1e-12)


@pytest.mark.parametrize("kind", ["paper", "mj", "spline"])
def test_derivatives_are_consistent(kind):
    dt = 1e-4
    t = time_grid(1.0, dt)
    tr = {
        "paper": lambda: paper_sinusoid(t),
        "mj": lambda: minimum_jerk(t, [0, 0.5], [0.8, 1.2], 1.0),
        "spline": lambda: periodic_spline(t, [[0, 0.5], [0.6, 1.0], [0.2, 1.4], [-0.3, 0.9]], 1.0),
    }[kind]()
    np.testing.assert_allclose(fd(tr.q, dt)[2:-2], tr.qd[2:-2], atol=1e-5)
    # a cubic spline's q'' is piecewise linear with kinks at the knots: looser there
    np.testing.assert_allclose(fd(tr.qd, dt)[2:-2], tr.qdd[2:-2], atol=1e-2 if kind == "spline" else 1e-3)


def test_minimum_jerk_boundary_conditions():
    t = time_grid(2.0, 1e-3)
    tr = minimum_jerk(t, [0.1, 0.2], [0.9, -0.4], 2.0)
    np.testing.assert_allclose(tr.q[0], [0.1, 0.2])
    np.testing.assert_allclose(tr.q[-1], [0.9, -0.4])
    for x in (tr.qd, tr.qdd):
        np.testing.assert_allclose(x[0], 0, atol=1e-12)
        np.testing.assert_allclose(x[-1], 0, atol=1e-9)
    # peak speed of a minimum-jerk reach is 1.875 x the mean speed
    assert np.abs(tr.qd[:, 0]).max() == pytest.approx(1.875 * 0.8 / 2.0, rel=1e-4)


def test_periodic_spline_closes_and_hits_via_points():
    pts = [[0, 0.5], [0.6, 1.0], [0.2, 1.4], [-0.3, 0.9]]
    t = time_grid(2.0, 1e-3)
    tr = periodic_spline(t, pts, 2.0)
    for i, p in enumerate(pts):
        np.testing.assert_allclose(tr.q[i * 500], p, atol=1e-12)
    np.testing.assert_allclose(tr.q[-1], tr.q[0], atol=1e-12)
    np.testing.assert_allclose(tr.qd[-1], tr.qd[0], atol=1e-9)


def test_bad_grid():
    with pytest.raises(ValueError, match="simulation.dt"):
        time_grid(1.0, 0.0)
    with pytest.raises(ValueError, match="trajectory.duration"):
        time_grid(1e-4, 1e-3)

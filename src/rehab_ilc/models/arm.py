"""The 2-DOF planar arm of the paper (eq. 1-2).

    M(q) q'' + C(q, q') q' + G(q) = tau - tau_d

Conventions (docs/decisions.md): angles from the +x axis, q2 relative to link 1,
gravity along -y; link lengths ``l1, l2``; centre-of-mass distances ``lc1, lc2`` from each
link's proximal joint; ``I_i`` the inertia about the centre of mass, so ``J_i = m_i lc_i^2 + I_i``.
``C`` is the standard Christoffel form (the paper's printed ``C11`` is a typo), which makes
``M' - 2C`` skew-symmetric.

The numerical kernels are module-level ``numba`` functions over a flat parameter vector
``p = [m1, m2, l1, l2, lc1, lc2, I1, I2, g]`` so that the simulation, batches and the
real-time loop share one implementation; :class:`TwoLinkArm` is the validated, frozen
parameter object and its methods are thin wrappers for use from Python.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from ..numerics.jit import leaf

if TYPE_CHECKING:
    from numpy.typing import ArrayLike

# Indices into the flat parameter vector.
M1, M2, L1, L2, LC1, LC2, I1, I2, G = range(9)
N_ARM_PARAMS = 9


@leaf
def dynamic_constants(p):
    """The constant parts of M, C and G, computed once per arm.

    Parameters
    ----------
    p : numpy.ndarray or tuple of float
        (N_ARM_PARAMS,) flat arm parameter vector ``[m1, m2, l1, l2, lc1, lc2, I1, I2, g]``
        (:attr:`TwoLinkArm.params`).

    Returns
    -------
    tuple of float
        ``(J1 + J2 + m2 l1^2, J2, m2 l1 lc2, g (m1 lc1 + m2 l1), g m2 lc2)`` (kg m^2, kg m^2,
        kg m^2, N m, N m), with ``J_i = m_i lc_i^2 + I_i``.
    """
    J1 = p[M1] * p[LC1] ** 2 + p[I1]
    J2 = p[M2] * p[LC2] ** 2 + p[I2]
    return (
        J1 + J2 + p[M2] * p[L1] ** 2,
        J2,
        p[M2] * p[L1] * p[LC2],
        p[G] * (p[M1] * p[LC1] + p[M2] * p[L1]),
        p[G] * p[M2] * p[LC2],
    )


@leaf
def mass_matrix_into(p, q, out):
    """Inertia matrix M(q) (kg m^2) written into ``out`` (2x2).

    Parameters
    ----------
    p : numpy.ndarray or tuple of float
        (N_ARM_PARAMS,) flat arm parameter vector ``[m1, m2, l1, l2, lc1, lc2, I1, I2, g]``
        (:attr:`TwoLinkArm.params`).
    q : numpy.ndarray
        (2,) joint angles (rad).
    out : numpy.ndarray
        (2, 2) output: receives M(q).
    """
    m11c, J2, m2l1lc2, _, _ = dynamic_constants(p)
    a = m2l1lc2 * math.cos(q[1])
    out[0, 0] = m11c + 2.0 * a
    out[0, 1] = J2 + a
    out[1, 0] = J2 + a
    out[1, 1] = J2


@leaf
def coriolis_matrix_into(p, q, qd, out):
    """Christoffel Coriolis/centrifugal matrix C(q, q') (kg m^2/s) written into ``out``.

    Parameters
    ----------
    p : numpy.ndarray or tuple of float
        (N_ARM_PARAMS,) flat arm parameter vector ``[m1, m2, l1, l2, lc1, lc2, I1, I2, g]``
        (:attr:`TwoLinkArm.params`).
    q : numpy.ndarray
        (2,) joint angles (rad).
    qd : numpy.ndarray
        (2,) joint velocities (rad/s).
    out : numpy.ndarray
        (2, 2) output: receives C(q, q').
    """
    h = dynamic_constants(p)[2] * math.sin(q[1])
    out[0, 0] = -h * qd[1]
    out[0, 1] = -h * (qd[0] + qd[1])
    out[1, 0] = h * qd[0]
    out[1, 1] = 0.0


@leaf
def gravity_torque_into(p, q, out):
    """Gravity torque G(q) (N m) written into ``out`` (2,).

    Parameters
    ----------
    p : numpy.ndarray or tuple of float
        (N_ARM_PARAMS,) flat arm parameter vector ``[m1, m2, l1, l2, lc1, lc2, I1, I2, g]``
        (:attr:`TwoLinkArm.params`).
    q : numpy.ndarray
        (2,) joint angles (rad).
    out : numpy.ndarray
        (2,) output: receives G(q) (N m).
    """
    _, _, _, g1c, g2c = dynamic_constants(p)
    c12 = math.cos(q[0] + q[1])
    out[0] = g1c * math.cos(q[0]) + g2c * c12
    out[1] = g2c * c12


# Largest angle increment (rad) that :func:`rotate` takes: its series are then exact to
# well below an ulp (the first omitted term, d^9/9!, is 5e-18 at 0.05 rad).
ROTATE_MAX = 0.05
# Taylor coefficients of sin and cos (multiplications: a division costs several times more)
_S3, _S5, _S7 = -1.0 / 6.0, 1.0 / 120.0, -1.0 / 5040.0
_C4, _C6, _C8 = 1.0 / 24.0, -1.0 / 720.0, 1.0 / 40320.0


@leaf
def rotate(c, s, d, b):
    """``(cos b, sin b)`` for ``b = a + d`` from ``c = cos a``, ``s = sin a`` and the small
    increment ``d`` (rad): Taylor series of cos d - 1 and sin d to d^8, within an ulp or two
    of libm for ``|d| <= ROTATE_MAX``; libm of ``b`` beyond.

    Why: the stages of one RK4 step move the angles by at most ``h q'``, a few hundredths of
    a radian, and rotating the start's sine and cosine by that costs a few multiplications
    instead of a libm call per angle and stage (the trigonometric calls were a quarter of a
    trial's time).

    Parameters
    ----------
    c : float
        ``cos a`` of the start angle ``a``.
    s : float
        ``sin a`` of the start angle ``a``.
    d : float
        The increment ``b - a`` (rad).
    b : float
        The end angle ``a + d`` (rad), evaluated by libm when ``|d| > ROTATE_MAX``.

    Returns
    -------
    tuple of float
        ``(cos b, sin b)``.
    """
    if abs(d) > ROTATE_MAX:
        return math.cos(b), math.sin(b)
    d2 = d * d
    sd = d + d * d2 * (_S3 + d2 * (_S5 + d2 * _S7))
    cm1 = d2 * (-0.5 + d2 * (_C4 + d2 * (_C6 + d2 * _C8)))
    return c + (c * cm1 - s * sd), s + (s * cm1 + c * sd)


@leaf
def chain_trig(q0, q1):
    """``(cos q1, sin q1, cos q2, sin q2, cos(q1 + q2), sin(q1 + q2))`` of a 2-link chain's
    angles (paper's numbering), from libm.

    Parameters
    ----------
    q0, q1 : float
        The chain's joint angles q1, q2 (rad), q2 relative to link 1.

    Returns
    -------
    tuple of float
        The six values above.
    """
    return math.cos(q0), math.sin(q0), math.cos(q1), math.sin(q1), math.cos(q0 + q1), math.sin(q0 + q1)


@leaf
def chain_trig_rotated(t, d0, d1, q0, q1):
    """:func:`chain_trig` at the angles ``q = q_start + d`` from the trig at ``q_start``: both
    angles rotated by :func:`rotate`, the sum by the addition theorems.

    Parameters
    ----------
    t : tuple of float or numpy.ndarray
        (6,) :func:`chain_trig` of the angles ``q_start`` (only its first four entries are read).
    d0, d1 : float
        The increments ``q - q_start`` of the two angles (rad).
    q0, q1 : float
        The angles ``q`` (rad), for libm when an increment exceeds ``ROTATE_MAX``.

    Returns
    -------
    tuple of float
        :func:`chain_trig` at ``q``.
    """
    c0, s0 = rotate(t[0], t[1], d0, q0)
    c1, s1 = rotate(t[2], t[3], d1, q1)
    return c0, s0, c1, s1, c0 * c1 - s0 * s1, s0 * c1 + c0 * s1


@leaf
def forward_dynamics_trig(d, c0, c1, s1, c01, v0, v1, t0, t1):
    """:func:`forward_dynamics` from ``cos q1, cos q2, sin q2, cos(q1 + q2)`` (in the paper's
    numbering) instead of the angles.

    Parameters
    ----------
    d : tuple of float
        :func:`dynamic_constants` of the arm.
    c0 : float
        ``cos q1``.
    c1 : float
        ``cos q2``.
    s1 : float
        ``sin q2``.
    c01 : float
        ``cos(q1 + q2)``.
    v0, v1 : float
        Joint velocities q1', q2' (rad/s).
    t0, t1 : float
        Net joint torques (N m), tau - tau_d of eq. 1.

    Returns
    -------
    tuple of float
        The joint accelerations ``(q1'', q2'')`` (rad/s^2).
    """
    m11c, m22, m2l1lc2, g1c, g2c = d
    m11 = m11c + 2.0 * m2l1lc2 * c1
    m12 = m22 + m2l1lc2 * c1
    h = m2l1lc2 * s1
    # C q'
    cq0 = -h * v1 * v0 - h * (v0 + v1) * v1
    cq1 = h * v0 * v0
    g0 = g1c * c0 + g2c * c01
    g1 = g2c * c01
    r0 = t0 - cq0 - g0
    r1 = t1 - cq1 - g1
    det = m11 * m22 - m12 * m12
    return (m22 * r0 - m12 * r1) / det, (m11 * r1 - m12 * r0) / det


@leaf
def forward_dynamics(d, q0, q1, v0, v1, t0, t1):
    """Joint accelerations (rad/s^2) for angles ``q``, velocities ``v`` and net torque ``t``.

    M q'' = tau - C q' - G solved with the closed-form 2x2 inverse (M is SPD). Scalars in
    and out: the integrator's hot path, with no arrays to create.

    Parameters
    ----------
    d : tuple of float
        :func:`dynamic_constants` of the arm.
    q0, q1 : float
        Joint angles (rad).
    v0, v1 : float
        Joint velocities (rad/s).
    t0, t1 : float
        Net joint torques (N m), tau - tau_d of eq. 1.

    Returns
    -------
    tuple of float
        The joint accelerations ``(q1'', q2'')`` (rad/s^2).
    """
    return forward_dynamics_trig(d, math.cos(q0), math.cos(q1), math.sin(q1), math.cos(q0 + q1), v0, v1, t0, t1)


@leaf
def forward_dynamics_into(p, q, qd, tau, out):
    """Joint accelerations q'' (rad/s^2) for the net joint torque ``tau`` (N m), into ``out``.

    Parameters
    ----------
    p : numpy.ndarray or tuple of float
        (N_ARM_PARAMS,) flat arm parameter vector ``[m1, m2, l1, l2, lc1, lc2, I1, I2, g]``
        (:attr:`TwoLinkArm.params`).
    q : numpy.ndarray
        (2,) joint angles (rad).
    qd : numpy.ndarray
        (2,) joint velocities (rad/s).
    tau : numpy.ndarray
        (2,) net joint torques (N m), tau - tau_d of eq. 1.
    out : numpy.ndarray
        (2,) output: receives q'' (rad/s^2).
    """
    out[0], out[1] = forward_dynamics(dynamic_constants(p), q[0], q[1], qd[0], qd[1], tau[0], tau[1])


@leaf
def inverse_dynamics_series(p, q, qd, qdd, out):
    """tau = M q'' + C q' + G (N m) at every sample.

    Parameters
    ----------
    p : numpy.ndarray or tuple of float
        (N_ARM_PARAMS,) flat arm parameter vector ``[m1, m2, l1, l2, lc1, lc2, I1, I2, g]``
        (:attr:`TwoLinkArm.params`).
    q : numpy.ndarray
        (N, 2) joint angles (rad).
    qd : numpy.ndarray
        (N, 2) joint velocities (rad/s).
    qdd : numpy.ndarray
        (N, 2) joint accelerations (rad/s^2).
    out : numpy.ndarray
        (N, 2) output: receives the joint torques (N m), row by row.
    """
    m11c, J2, m2l1lc2, g1c, g2c = dynamic_constants(p)
    for i in range(q.shape[0]):
        a = m2l1lc2 * math.cos(q[i, 1])
        h = m2l1lc2 * math.sin(q[i, 1])
        m11 = m11c + 2.0 * a
        m12 = J2 + a
        c12 = math.cos(q[i, 0] + q[i, 1])
        g0 = g1c * math.cos(q[i, 0]) + g2c * c12
        g1 = g2c * c12
        v0, v1 = qd[i, 0], qd[i, 1]
        out[i, 0] = m11 * qdd[i, 0] + m12 * qdd[i, 1] + (-h * v1) * v0 + (-h * (v0 + v1)) * v1 + g0
        out[i, 1] = m12 * qdd[i, 0] + J2 * qdd[i, 1] + (h * v0) * v0 + g1


@leaf
def chain_kinematics(l1, l2, q0, q1):
    """End point (x, y) of a planar 2-link chain (m) and its Jacobian, as scalars.

    Parameters
    ----------
    l1, l2 : float
        Link lengths (m).
    q0, q1 : float
        Joint angles q1, q2 (rad).

    Returns
    -------
    tuple of float
        ``(x, y, j00, j01, j10, j11)``: the end point (m) and the Jacobian d(x, y)/dq (m/rad),
        row-major.
    """
    return chain_kinematics_trig(l1, l2, math.cos(q0), math.sin(q0), math.cos(q0 + q1), math.sin(q0 + q1))


@leaf
def chain_kinematics_trig(l1, l2, c1, s1, c12, s12):
    """:func:`chain_kinematics` from ``cos q1, sin q1, cos(q1 + q2), sin(q1 + q2)``.

    Parameters
    ----------
    l1, l2 : float
        Link lengths (m).
    c1 : float
        ``cos q1``.
    s1 : float
        ``sin q1``.
    c12 : float
        ``cos(q1 + q2)``.
    s12 : float
        ``sin(q1 + q2)``.

    Returns
    -------
    tuple of float
        ``(x, y, j00, j01, j10, j11)``, as :func:`chain_kinematics`.
    """
    j00 = -l1 * s1 - l2 * s12
    j01 = -l2 * s12
    j10 = l1 * c1 + l2 * c12
    j11 = l2 * c12
    return l1 * c1 + l2 * c12, l1 * s1 + l2 * s12, j00, j01, j10, j11


@leaf
def forward_kinematics_into(p, q, out):
    """End-effector position (x, y) in metres, into ``out``.

    Parameters
    ----------
    p : numpy.ndarray or tuple of float
        (N_ARM_PARAMS,) flat arm parameter vector ``[m1, m2, l1, l2, lc1, lc2, I1, I2, g]``
        (:attr:`TwoLinkArm.params`).
    q : numpy.ndarray
        (2,) joint angles (rad).
    out : numpy.ndarray
        (2,) output: receives (x, y) (m).
    """
    out[0], out[1], _, _, _, _ = chain_kinematics(p[L1], p[L2], q[0], q[1])


@leaf
def jacobian_into(p, q, out):
    """End-effector Jacobian d(x, y)/dq (m/rad), into ``out`` (2x2).

    Parameters
    ----------
    p : numpy.ndarray or tuple of float
        (N_ARM_PARAMS,) flat arm parameter vector ``[m1, m2, l1, l2, lc1, lc2, I1, I2, g]``
        (:attr:`TwoLinkArm.params`).
    q : numpy.ndarray
        (2,) joint angles (rad).
    out : numpy.ndarray
        (2, 2) output: receives the Jacobian.
    """
    _, _, out[0, 0], out[0, 1], out[1, 0], out[1, 1] = chain_kinematics(p[L1], p[L2], q[0], q[1])


def _pair(name: str, value, *, positive: bool = True, allow_zero: bool = False) -> tuple[float, float]:
    try:
        a, b = (float(v) for v in value)
    except (TypeError, ValueError):
        raise ValueError(f"arm.{name}: expected two numbers [joint1, joint2], got {value!r}") from None
    for v in (a, b):
        if not math.isfinite(v):
            raise ValueError(f"arm.{name}: must be finite, got {value!r}")
        if positive and (v < 0 or (v == 0 and not allow_zero)):
            rng = ">= 0" if allow_zero else "> 0"
            raise ValueError(f"arm.{name}: each value must be {rng}, got {value!r}")
    return (a, b)


@dataclass(frozen=True)
class TwoLinkArm:
    """Frozen, validated parameters of the 2-DOF arm. The defaults are the paper's section 4
    values (docs/decisions.md).

    Attributes
    ----------
    masses : tuple of float
        (m1, m2) in kg, > 0.
    lengths : tuple of float
        (l1, l2) link lengths in m, > 0.
    com : tuple of float
        (lc1, lc2) centre-of-mass distance from the proximal joint in m, >= 0.
    inertias : tuple of float
        (I1, I2) inertia about the centre of mass in kg m^2, >= 0.
    gravity : float
        g in m/s^2 (acts along -y), >= 0.
    """

    masses: tuple[float, float] | Sequence[float] = (1.0, 1.0)
    lengths: tuple[float, float] | Sequence[float] = (0.5, 0.5)
    com: tuple[float, float] | Sequence[float] = (0.25, 0.25)
    inertias: tuple[float, float] | Sequence[float] = (0.1, 0.1)
    gravity: float = 9.8

    def __post_init__(self):
        object.__setattr__(self, "masses", _pair("masses", self.masses))
        object.__setattr__(self, "lengths", _pair("lengths", self.lengths))
        object.__setattr__(self, "com", _pair("com", self.com, allow_zero=True))
        object.__setattr__(self, "inertias", _pair("inertias", self.inertias, allow_zero=True))
        g = float(self.gravity)
        if not math.isfinite(g) or g < 0:
            raise ValueError(f"arm.gravity: must be a finite number >= 0 (m/s^2), got {self.gravity!r}")
        object.__setattr__(self, "gravity", g)
        # M must be positive definite for every q: J2 > 0 and J1 > 0 suffice for a 2-link arm
        # (det M = J1 J2 + m2 l1^2 J2 - (m2 l1 lc2 c2)^2 >= J1 J2 + m2 l1^2 I2 > 0).
        m, lc, l1, inertia = self.masses, self.com, self.lengths[0], self.inertias
        terms = {
            "masses": m[0] + m[1],
            "com": m[1] * lc[1] * lc[1] + m[0] * lc[0] * lc[0],
            "lengths": m[1] * l1 * l1,
            "inertias": inertia[0] + inertia[1],
        }
        for name, v in terms.items():  # x * x, not x ** 2: a huge value gives inf, not OverflowError
            if not math.isfinite(v):
                raise ValueError(
                    f"arm.{name}: the arm's inertia overflows (no arm has values this large), "
                    f"got {list(getattr(self, name))}"
                )
        if self.masses[1] * self.com[1] ** 2 + self.inertias[1] <= 0:
            raise ValueError("arm.inertias: link 2 has zero inertia about joint 2 (set inertias[1] > 0 or com[1] > 0)")
        if self.masses[0] * self.com[0] ** 2 + self.inertias[0] <= 0:
            raise ValueError("arm.inertias: link 1 has zero inertia about joint 1 (set inertias[0] > 0 or com[0] > 0)")

    @property
    def params(self) -> np.ndarray:
        """Flat parameter vector ``[m1, m2, l1, l2, lc1, lc2, I1, I2, g]`` used by the kernels.

        Returns
        -------
        numpy.ndarray
            (N_ARM_PARAMS,) float64 array.
        """
        return np.array([*self.masses, *self.lengths, *self.com, *self.inertias, self.gravity], dtype=np.float64)

    def mass_matrix(self, q: ArrayLike) -> np.ndarray:
        """M(q), the inertia matrix, at the joint angles ``q``.

        Parameters
        ----------
        q : array-like
            (2,) joint angles (rad).

        Returns
        -------
        numpy.ndarray
            (2, 2) M(q) (kg m^2).
        """
        out = np.empty((2, 2))
        mass_matrix_into(self.params, np.asarray(q, dtype=np.float64), out)
        return out

    def coriolis_matrix(self, q: ArrayLike, qd: ArrayLike) -> np.ndarray:
        """C(q, q') in the Christoffel form, at the joint angles ``q`` and velocities ``qd``.

        Parameters
        ----------
        q : array-like
            (2,) joint angles (rad).
        qd : array-like
            (2,) joint velocities (rad/s).

        Returns
        -------
        numpy.ndarray
            (2, 2) C(q, q') (kg m^2/s).
        """
        out = np.empty((2, 2))
        coriolis_matrix_into(self.params, np.asarray(q, dtype=np.float64), np.asarray(qd, dtype=np.float64), out)
        return out

    def gravity_torque(self, q: ArrayLike) -> np.ndarray:
        """G(q), the gravity torque, at the joint angles ``q``.

        Parameters
        ----------
        q : array-like
            (2,) joint angles (rad).

        Returns
        -------
        numpy.ndarray
            (2,) G(q) (N m).
        """
        out = np.empty(2)
        gravity_torque_into(self.params, np.asarray(q, dtype=np.float64), out)
        return out

    def forward_dynamics(self, q: ArrayLike, qd: ArrayLike, tau: ArrayLike) -> np.ndarray:
        """q'' for the net joint torque ``tau`` at ``q`` and ``qd``.

        Parameters
        ----------
        q : array-like
            (2,) joint angles (rad).
        qd : array-like
            (2,) joint velocities (rad/s).
        tau : array-like
            (2,) net joint torques (N m), i.e. tau - tau_d of eq. 1.

        Returns
        -------
        numpy.ndarray
            (2,) joint accelerations q'' (rad/s^2).
        """
        out = np.empty(2)
        forward_dynamics_into(
            self.params,
            np.asarray(q, dtype=np.float64),
            np.asarray(qd, dtype=np.float64),
            np.asarray(tau, dtype=np.float64),
            out,
        )
        return out

    def inverse_dynamics(self, q: ArrayLike, qd: ArrayLike, qdd: ArrayLike) -> np.ndarray:
        """tau = M q'' + C q' + G for ``q``, ``qd`` and ``qdd``.

        Parameters
        ----------
        q : array-like
            (2,) joint angles (rad).
        qd : array-like
            (2,) joint velocities (rad/s).
        qdd : array-like
            (2,) joint accelerations (rad/s^2).

        Returns
        -------
        numpy.ndarray
            (2,) joint torques tau (N m).
        """
        q = np.asarray(q, dtype=np.float64)
        qd = np.asarray(qd, dtype=np.float64)
        return (
            self.mass_matrix(q) @ np.asarray(qdd, dtype=np.float64)
            + self.coriolis_matrix(q, qd) @ qd
            + self.gravity_torque(q)
        )

    def forward_kinematics(self, q: ArrayLike) -> np.ndarray:
        """End-effector (x, y) at the joint angles ``q``.

        Parameters
        ----------
        q : array-like
            (2,) joint angles (rad).

        Returns
        -------
        numpy.ndarray
            (2,) end-effector position (x, y) (m).
        """
        out = np.empty(2)
        forward_kinematics_into(self.params, np.asarray(q, dtype=np.float64), out)
        return out

    def jacobian(self, q: ArrayLike) -> np.ndarray:
        """End-effector Jacobian d(x, y)/dq at the joint angles ``q``.

        Parameters
        ----------
        q : array-like
            (2,) joint angles (rad).

        Returns
        -------
        numpy.ndarray
            (2, 2) Jacobian d(x, y)/dq (m/rad).
        """
        out = np.empty((2, 2))
        jacobian_into(self.params, np.asarray(q, dtype=np.float64), out)
        return out

"""The control laws, one compiled implementation each.

Every law is evaluated once per control period by :func:`control_step`, which the
simulation kernel, batches and the real-time loop all call; it dispatches to the law's own
step, by the registry of :mod:`rehab_ilc.control.registry` (where a law is added). A law sees
only measurements (``q_m``, ``q_m'``) and the desired trajectory, never the plant's true state.

Laws (``kind``):

* ``PD``:      ``tau = K_P e + K_D e'``
* ``PID``:     ``tau = K_P e + K_I int_0^t e + K_D e'``
* ``PID_ILC``: ``tau = K_P e + K_D e' + u_k(t)``, the feedforward ``u_k`` learned between trials
  (:mod:`rehab_ilc.control.learning`); ``d_ilc`` is the same law learning from ``e'`` alone
  (D-type ILC).
* ``AILC``:    eq. 5 of the paper after Tayebi (2004), docs/decisions.md (``e = q_d - q_m``)::

      tau_k(t)   = K_P e_k(t) + K_D e_k'(t) + phi(q_k, q_k', e_k') theta_k(t)
      theta_k(t) = theta_{k-1}(t) + Gamma phi^T e_k'(t),     theta_{-1} = 0
      phi        = [psi(q, q'), s(e')]                      (2 x m)

  with ``s = sgn`` (faithful, ``switching = "sign"``, ``sgn(0) = 0``) or the boundary layer
  ``s = sat(e'/eps)``; robust variants: forgetting ``theta_k = (1 - lambda) theta_{k-1} + ...``
  and projection of ``theta_k`` onto the box ``[theta_min, theta_max]``.

* ``COMBINED``: Figure 4, an impedance (force) loop around the position-learning loop.
  The outer loop turns the measured contact force into a compliant reference by the target
  impedance of eq. 4 in joint space,
  ``M_d e_c'' + C_d e_c' + S_d e_c = J(q_m)^T (F_d - F_m)``, ``q_c = q_d - e_c``,
  integrated once per period (semi-implicit Euler); the inner loop is eq. 5 tracking
  ``q_c`` (its errors ``q_c - q_m``), plus ``-J^T F_m`` to cancel the measured interaction
  so that the learned theta only has to carry what repeats (the arm's own dynamics), while
  the patient's trial-to-trial change is answered at once through the measurement. See
  README "The combined controller" for the reasoning.

Errors are ``e = q_r - q_m`` (rad) and ``e' = q_r' - q_m'`` (rad/s) with the reference
``q_r = q_d`` (``q_c`` for COMBINED); forces in N, torques in N m.

Force limit (every kind): above ``f_yield`` the controller yields, more the closer ``|F_m|``
comes to the limit ``f_max``, by ``s = 1 - (1 - yield_scale)(|F_m| - f_yield)/(f_max - f_yield)``
(at least ``yield_scale``). The combined law yields through its admittance: target stiffness
and damping are scaled by ``s`` and the force term ``-J^T F_m`` by ``2s - 1`` (cancelling
when free, assisting the patient's push when fully yielded), so the compliant reference gives
way to the patient while the inner loop stays stiff to follow it. Laws without an admittance
can only push less: their feedback and adaptation act on errors scaled by ``s``. Continuous
in the force, so yielding excites no transient of its own. ``state[S_YIELD] = 1 - s`` records
how much it yielded. A force that reaches ``f_max`` all the same cuts the trial (the kernel).

Loops with delay (the muscles' valves): ``update_in_trial = False`` applies theta_{k-1}
unchanged during the trial and learns between trials (:func:`theta_update_between_trials`,
the same update with a look-ahead); ``regressor_on_reference`` evaluates psi on the tracked
reference, making ``phi theta`` pure feedforward.
"""

from __future__ import annotations

import math
from collections import namedtuple

import numpy as np

from ..models.arm import chain_kinematics
from ..numerics.jit import kernel, leaf, leaf_inline
from . import registry

# Controller kinds: each registered law's code (rehab_ilc.control.registry)
KIND_CODES = {name: registry.code(name) for name in registry.LAWS}
PD, PID, PID_ILC, AILC, COMBINED = (KIND_CODES[k] for k in ("pd", "pid", "pid_ilc", "ailc", "combined"))

# Layout of the controller's own state (explicit, passed in and out every period): what every
# law has, then from S_OWN on each law's own entries (Law.state)
S_INTEG, S_EC, S_EDC, S_YIELD = 0, 2, 4, 6
S_OWN = 7
N_CONTROLLER_STATE = S_OWN + max(len(law.state) for law in registry.LAWS.values())

# Switching function of the last column of phi.
SWITCH_SIGN, SWITCH_SAT = 0, 1
SWITCH_CODES = {"sign": SWITCH_SIGN, "sat": SWITCH_SAT}

# Regressors psi(q, q') (2 x (m-1)). Adding one: give it a code and a column count here and
# a branch in ``psi_into``; the rest of the package picks it up by name.
REG_PAPER, REG_GRAVITY, REG_NONE = 0, 1, 2
REGRESSORS = {
    # docs/decisions.md: [[cos q1, cos(q1+q2), q1', 0], [0, cos(q1+q2), 0, q2']]
    "paper": (REG_PAPER, 4),
    # gravity only: [[cos q1, cos(q1+q2)], [0, cos(q1+q2)]]
    "gravity": (REG_GRAVITY, 2),
    # no model at all: phi = s(e'), theta is the scalar bound beta
    "none": (REG_NONE, 0),
}

# Vectors are tuples of floats, matrices tuples of rows: no reference counting when the
# compiled code reads them, which with arrays costs more than the law itself.
ControllerParams = namedtuple(
    "ControllerParams",
    [
        "kind",  # int, the law's code (KIND_CODES)
        "kp",  # (2,) N m/rad, diagonal of K_P
        "ki",  # (2,) N m/(rad s), diagonal of K_I (PID only)
        "kd",  # (2,) N m s/rad, diagonal of K_D
        "gamma",  # (m*m,) Gamma of eq. 5, symmetric positive definite, row-major
        "gamma_diagonal",  # bool: Gamma is diagonal (then only its diagonal is read)
        "switching",  # int, SWITCH_SIGN or SWITCH_SAT
        "eps",  # float, boundary-layer width in rad/s (SWITCH_SAT)
        "forgetting",  # float in [0, 1), lambda
        "project",  # bool, project theta onto [theta_min, theta_max]
        "theta_min",  # (m,)
        "theta_max",  # (m,)
        "regressor",  # int, a code of REGRESSORS
        "m_d",  # (2,) target inertia of eq. 4 (kg m^2), COMBINED
        "c_d",  # (2,) target damping (N m s/rad)
        "s_d",  # (2,) target stiffness (N m/rad)
        "lengths",  # (2,) link lengths for J(q_m) (m): kinematics are known, dynamics are not
        "force_feedforward",  # bool, add -J^T F_m (COMBINED)
        "f_yield",  # float, contact force magnitude (N) above which the controller yields
        "f_max",  # float, the force limit (N), where the yield is complete
        "yield_scale",  # float in (0, 1], what is left of the push at f_max
        "update_in_trial",  # bool: eq. 5 as printed (True) or the previous-trial form (False)
        "regressor_on_reference",  # bool: psi(q_r, q_r') on the tracked reference instead of psi(q_m, q_m')
        # (L,) the codes of the registered laws: its length is part of the compiled type, so a
        # kernel cached before another law was registered is compiled anew, not reused
        "laws",
    ],
)


# What a law reads and writes each period, by name (its parameters are ControllerParams)
Reference = namedtuple(
    "Reference",
    [
        "q_des",
        "qd_des",  # (N+1, 2) the desired trajectory, rad, rad/s, read at row i
        "f_des",  # (N+1, 2) the desired contact force, N
    ],
)
Measured = namedtuple("Measured", ["q", "qd", "f"])  # (2,) each: q_m (rad), q_m' (rad/s), F_m (N)
Learned = namedtuple(
    "Learned",
    [
        "u_ff",  # (N+1, 2) the PID-ILC feedforward of this trial, N m
        "theta_prev",  # (N+1, m) theta_{k-1} (AILC)
    ],
)
LawOut = namedtuple(
    "LawOut",
    [
        "theta",  # (N+1, m) receives theta_k(t_i)
        "phi",  # (2, m) scratch
        "e",
        "ed",  # (2,) receive the tracking errors the law used (what the learning sees)
        "tau",  # (2,) receives the torque, N m
    ],
)


@leaf_inline
def psi_into(regressor, q0, q1, qd0, qd1, out):
    """Write psi(q, q') into the first columns of ``out`` (2 x m); returns its column count.

    Parameters
    ----------
    regressor : int
        The regressor's code in :data:`REGRESSORS` (``REG_PAPER``, ``REG_GRAVITY``, ``REG_NONE``).
    q0, q1 : float
        The joint angles q_1, q_2 psi is evaluated at (rad).
    qd0, qd1 : float
        The joint velocities q_1', q_2' (rad/s).
    out : numpy.ndarray
        (2, m) phi: psi is written into its first columns, the others are left as they are.

    Returns
    -------
    int
        The number of columns written, m - 1 (4, 2 or 0): the index of phi's switching column.
    """
    if regressor == REG_PAPER:
        c12 = math.cos(q0 + q1)
        out[0, 0] = math.cos(q0)
        out[0, 1] = c12
        out[0, 2] = qd0
        out[0, 3] = 0.0
        out[1, 0] = 0.0
        out[1, 1] = c12
        out[1, 2] = 0.0
        out[1, 3] = qd1
        return 4
    if regressor == REG_GRAVITY:
        c12 = math.cos(q0 + q1)
        out[0, 0] = math.cos(q0)
        out[0, 1] = c12
        out[1, 0] = 0.0
        out[1, 1] = c12
        return 2
    return 0


@leaf
def switching_value(switching, ed, eps):
    """sgn(e') with sgn(0) = 0, or the boundary layer sat(e'/eps).

    Parameters
    ----------
    switching : int
        ``SWITCH_SIGN`` (sgn) or ``SWITCH_SAT`` (the boundary layer).
    ed : float
        One joint's velocity error e' (rad/s).
    eps : float
        The boundary layer's width (rad/s); read with ``SWITCH_SAT`` only.

    Returns
    -------
    float
        s(e'), in [-1, 1].
    """
    if switching == SWITCH_SAT:
        s = ed / eps
        if s > 1.0:
            return 1.0
        if s < -1.0:
            return -1.0
        return s
    if ed > 0.0:
        return 1.0
    if ed < 0.0:
        return -1.0
    return 0.0


@leaf_inline
def phi_into(regressor, switching, eps, q0, q1, qd0, qd1, ed0, ed1, out):
    """phi(q, q', e') = [psi(q, q'), s(e')] of eq. 5, written into ``out`` (2 x m).

    Parameters
    ----------
    regressor : int
        The regressor's code in :data:`REGRESSORS`.
    switching : int
        ``SWITCH_SIGN`` or ``SWITCH_SAT``, the switching function s of the last column.
    eps : float
        The boundary layer's width (rad/s), for ``SWITCH_SAT``.
    q0, q1 : float
        The joint angles psi is evaluated at (rad).
    qd0, qd1 : float
        The joint velocities psi is evaluated at (rad/s).
    ed0, ed1 : float
        The velocity errors e' of joints 1 and 2 (rad/s), the argument of s.
    out : numpy.ndarray
        (2, m), receives phi: psi in its first m - 1 columns, s(e') in the last.
    """
    c = psi_into(regressor, q0, q1, qd0, qd1, out)
    out[0, c] = switching_value(switching, ed0, eps)
    out[1, c] = switching_value(switching, ed1, eps)


@leaf
def jacobian_t_times(lengths, q0, q1, f0, f1):
    """J(q)^T f for the planar 2-link chain (N m from N), as a pair.

    Parameters
    ----------
    lengths : tuple of float
        (2,) the link lengths l_1, l_2 (m).
    q0, q1 : float
        The joint angles (rad).
    f0, f1 : float
        The force's x and y components (N).

    Returns
    -------
    tuple of float
        The joint torques ``(tau_1, tau_2)`` (N m).
    """
    _, _, j00, j01, j10, j11 = chain_kinematics(lengths[0], lengths[1], q0, q1)
    return j00 * f0 + j10 * f1, j01 * f0 + j11 * f1


def _dispatch_source() -> str:
    """The source of :func:`control_step` from the registry: the yield, each law's reference
    hook, the PD tracking every law shares, then each law's own term; laws that share a
    hook or a term share its branch, so each is compiled once."""

    def grouped(attr: str) -> dict:
        groups: dict = {}
        for name, law in registry.LAWS.items():
            for path in law.terms if attr == "terms" else (law.reference,) if law.reference else ():
                groups.setdefault(path, []).append(KIND_CODES[name])
        return groups

    def test(codes):
        return " or ".join(f"ctrl.kind == {c}" for c in codes)

    lines = [
        "def control_step(ctrl, dt, i, ref, meas, state, learned, out):",
        "    scale = yield_scale(ctrl, meas.f, state)",
    ]
    for hook, codes in grouped("reference").items():
        lines += [f"    if {test(codes)}:", f"        {_name(hook)}(ctrl, dt, i, ref, meas, state, scale)"]
    stiff = [KIND_CODES[n] for n, law in registry.LAWS.items() if law.stiff_inner]
    lines += [
        f"    inner = 1.0 if {test(stiff)} else scale" if stiff else "    inner = scale",
        "    tracking_pd(ctrl, dt, i, ref, meas, state, out, inner)",
    ]
    for term, codes in grouped("terms").items():
        lines += [
            f"    if {test(codes)}:",
            f"        {_name(term)}(ctrl, dt, i, ref, meas, state, learned, out, scale, inner)",
        ]
    return "\n".join(lines) + "\n"


def _name(path: str) -> str:
    return path.replace(".", "_").replace(":", "__")


def _make_control_step():
    """:func:`control_step` generated from the registry (numba inlines it into the loops that
    call it; it is not cached itself, they are)."""
    import importlib

    from numba import njit

    namespace = {"yield_scale": yield_scale, "tracking_pd": tracking_pd}
    for law in registry.LAWS.values():
        for path in ((law.reference,) if law.reference else ()) + law.terms:
            if path:
                module, function = path.split(":")
                namespace[_name(path)] = (
                    globals()[function] if module == __name__ else getattr(importlib.import_module(module), function)
                )
    exec(compile(_dispatch_source(), __file__, "exec"), namespace)
    step = njit(_nrt=False, error_model="numpy", inline="always")(namespace["control_step"])
    step.__doc__ = _CONTROL_STEP_DOC
    return step


_CONTROL_STEP_DOC = """One control period, sample ``i``, of the law ``ctrl.kind``; writes the torque into
    ``out.tau`` (2,).

    Generated from the registry (:mod:`rehab_ilc.control.registry`): the yield
    (:func:`yield_scale`), the law's reference hook if it has one, the PD tracking of the
    reference every law shares (:func:`tracking_pd`), the law's own term. Trajectories are
    whole arrays read at row ``i`` (no views in the hot path).

    Parameters
    ----------
    ctrl : ControllerParams
        The law's parameters; ``ctrl.kind`` is the law's code (``KIND_CODES``).
    dt : float
        The control period (s).
    i : int
        The sample: the row of ``ref`` and ``learned`` read, and of ``out.theta`` written.
    ref : Reference
        The :data:`Reference`: desired angles (rad), velocities (rad/s) and contact force (N),
        (N+1, 2) each.
    meas : Measured
        Measured at this sample (:data:`Measured`): ``q_m`` (rad), ``qd_m`` (rad/s) (2,) and the
        contact force ``f_m`` (2,, N, zeros without a patient).
    state : numpy.ndarray
        (N_CONTROLLER_STATE,) the controller's own state, updated in place: PID integrator, the
        impedance filter's ``e_c, e_c'``, the yield, each law's own entries.
    learned : Learned
        The :data:`Learned`: the PID-ILC feedforward ``u_ff`` (N+1, 2) (N m), theta_{k-1} (N+1, m).
    out : LawOut
        The :data:`LawOut` that receives theta_k(t_i), the tracking errors the law used (what the
        learning sees) and the torque (N m).
    """


@leaf
def yield_scale(ctrl, f_m, state):
    """What is left of the push at the measured force ``f_m``: 1 up to ``f_yield``, down
    continuously to ``yield_scale`` at ``f_max``; ``state[S_YIELD]`` records ``1 - s``.

    Parameters
    ----------
    ctrl : ControllerParams
        The law's parameters; reads ``f_yield``, ``f_max`` (N) and ``yield_scale``.
    f_m : numpy.ndarray
        (2,) the measured contact force F_m, x and y (N); its magnitude is compared.
    state : numpy.ndarray
        (N_CONTROLLER_STATE,) the controller's state; ``state[S_YIELD]`` receives ``1 - s``.

    Returns
    -------
    float
        The yield s, in [``yield_scale``, 1].
    """
    fmag = math.sqrt(f_m[0] * f_m[0] + f_m[1] * f_m[1])
    scale = 1.0
    if fmag > ctrl.f_yield:
        scale = 1.0 - (1.0 - ctrl.yield_scale) * (fmag - ctrl.f_yield) / (ctrl.f_max - ctrl.f_yield)
        if scale < ctrl.yield_scale:
            scale = ctrl.yield_scale
    state[S_YIELD] = 1.0 - scale
    return scale


@leaf
def tracking_pd(ctrl, dt, i, ref, meas, state, out, inner):
    """The errors against the tracked reference ``q_d - e_c`` into ``out.e``, ``out.ed``, the
    integrator advanced, and ``out.tau = inner (K_P e + K_D e')``.

    Parameters
    ----------
    ctrl : ControllerParams
        The law's parameters; reads ``kp`` and ``kd``, the diagonals of K_P and K_D.
    dt : float
        The control period (s), the integrator's step (rectangle rule, ``int e += e dt``).
    i : int
        The sample, the row of ``ref`` read.
    ref : Reference
        The desired trajectory; reads ``q_des`` (rad) and ``qd_des`` (rad/s), (N+1, 2).
    meas : Measured
        This sample's measurements; reads ``q`` (q_m, rad) and ``qd`` (q_m', rad/s), (2,).
    state : numpy.ndarray
        (N_CONTROLLER_STATE,) the controller's state: ``e_c``, ``e_c'`` (``S_EC``, ``S_EDC``)
        read, the integrator (``S_INTEG``) advanced in place.
    out : LawOut
        Receives ``e`` (rad), ``ed`` (rad/s) and ``tau`` (N m), (2,) each.
    inner : float
        The factor on the PD torque: 1 for a law whose inner loop stays stiff, the yield s
        otherwise.
    """
    q_des, qd_des, _ = ref
    q_m, qd_m, _ = meas
    e, ed, tau = out.e, out.ed, out.tau
    for j in range(2):
        e[j] = q_des[i, j] - state[S_EC + j] - q_m[j]
        ed[j] = qd_des[i, j] - state[S_EDC + j] - qd_m[j]
        state[S_INTEG + j] += e[j] * dt
    for j in range(2):
        tau[j] = inner * (ctrl.kp[j] * e[j] + ctrl.kd[j] * ed[j])


@leaf
def pid_term(ctrl, dt, i, ref, meas, state, learned, out, scale, inner):
    """``pid``: ``+ K_I int e``.

    Parameters
    ----------
    ctrl : ControllerParams
        The law's parameters; reads ``ki``, the diagonal of K_I (N m/(rad s)).
    dt : float
        The control period (s); not read by this term.
    i : int
        The sample; not read by this term.
    ref : Reference
        The desired trajectory; not read by this term.
    meas : Measured
        This sample's measurements; not read by this term.
    state : numpy.ndarray
        (N_CONTROLLER_STATE,) the controller's state; reads the integrator ``int e`` (rad s) at
        ``S_INTEG``.
    learned : Learned
        What earlier trials taught; not read by this term.
    out : LawOut
        ``out.tau`` (2,, N m) receives the term, added.
    scale : float
        The yield s; not read by this term.
    inner : float
        The factor on the term: 1 for a stiff inner loop, the yield s otherwise.
    """
    for j in range(2):
        out.tau[j] += inner * ctrl.ki[j] * state[S_INTEG + j]


@leaf
def feedforward_term(ctrl, dt, i, ref, meas, state, learned, out, scale, inner):
    """``pid_ilc``, ``d_ilc``: ``+ u_k(t)``, the feedforward learned between trials.

    Parameters
    ----------
    ctrl : ControllerParams
        The law's parameters; not read by this term.
    dt : float
        The control period (s); not read by this term.
    i : int
        The sample, the row of ``learned.u_ff`` added.
    ref : Reference
        The desired trajectory; not read by this term.
    meas : Measured
        This sample's measurements; not read by this term.
    state : numpy.ndarray
        (N_CONTROLLER_STATE,) the controller's state; not read by this term.
    learned : Learned
        Reads ``u_ff`` (N+1, 2), this trial's feedforward u_k (N m).
    out : LawOut
        ``out.tau`` (2,, N m) receives ``u_k(t_i)``, added (not scaled by the yield).
    scale : float
        The yield s; not read by this term.
    inner : float
        The factor on feedback; not read by this term.
    """
    for j in range(2):
        out.tau[j] += learned.u_ff[i, j]


@leaf_inline
def adaptive_term(ctrl, dt, i, ref, meas, state, learned, out, scale, inner):
    """``ailc``: eq. 5's ``+ phi theta_k``, theta_k(t_i) into ``out.theta`` (updated from the
    velocity error scaled by ``inner``, or theta_{k-1} applied as it is).

    Parameters
    ----------
    ctrl : ControllerParams
        The law's parameters; reads the regressor, the switching function and ``eps``,
        ``regressor_on_reference``, ``update_in_trial`` and those of :func:`theta_update_at`.
    dt : float
        The control period (s); not read by this term.
    i : int
        The sample, the row of ``ref``, ``learned.theta_prev`` and ``out.theta``.
    ref : Reference
        The desired trajectory; ``q_des`` (rad) and ``qd_des`` (rad/s) are read with
        ``regressor_on_reference`` (psi on the tracked reference ``q_d - e_c``).
    meas : Measured
        This sample's measurements; ``q`` (rad) and ``qd`` (rad/s), where psi is evaluated
        without ``regressor_on_reference``.
    state : numpy.ndarray
        (N_CONTROLLER_STATE,) the controller's state; ``e_c``, ``e_c'`` read with
        ``regressor_on_reference``.
    learned : Learned
        Reads ``theta_prev`` (N+1, m), theta_{k-1}.
    out : LawOut
        ``out.ed`` (rad/s) read, the error :func:`tracking_pd` wrote; ``out.phi`` (2, m) receives
        phi, ``out.theta`` (N+1, m) theta_k(t_i) at row ``i``, and ``out.tau`` (N m)
        ``phi theta_k``, added.
    scale : float
        The yield s; not read by this term.
    inner : float
        The factor on the velocity error that drives the in-trial update: 1 for a stiff inner
        loop, the yield s otherwise.
    """
    q_des, qd_des, _ = ref
    q_m, qd_m, _ = meas
    theta_prev = learned.theta_prev
    theta, phi, ed, tau = out.theta, out.phi, out.ed, out.tau
    m = theta.shape[1]
    if ctrl.regressor_on_reference:
        # psi on the reference the loop tracks (q_d - e_c), not on the measured state:
        # then phi theta is pure feedforward, with no feedback through the learned theta
        # (the desired-compensation form of Sadegh & Horowitz 1990)
        phi_into(
            ctrl.regressor,
            ctrl.switching,
            ctrl.eps,
            q_des[i, 0] - state[S_EC],
            q_des[i, 1] - state[S_EC + 1],
            qd_des[i, 0] - state[S_EDC],
            qd_des[i, 1] - state[S_EDC + 1],
            ed[0],
            ed[1],
            phi,
        )
    else:
        phi_into(ctrl.regressor, ctrl.switching, ctrl.eps, q_m[0], q_m[1], qd_m[0], qd_m[1], ed[0], ed[1], phi)
    if ctrl.update_in_trial:
        theta_update_at(ctrl, phi, inner * ed[0], inner * ed[1], theta_prev, theta, i)
    else:
        # previous-trial form: theta_k was learned between trials, it is only applied here
        for a in range(m):
            theta[i, a] = theta_prev[i, a]
    for j in range(2):
        s = 0.0
        for a in range(m):
            s += phi[j, a] * theta[i, a]
        tau[j] += s


@leaf
def admittance_reference(ctrl, dt, i, ref, meas, state, scale):
    """``combined``'s reference hook: eq. 4 as an admittance moves the tracked reference to
    ``q_c = q_d - e_c``, ``e_c'' = M_d^-1 (J^T (F_d - F_m) - C_d e_c' - S_d e_c)``, integrated once
    per period (semi-implicit Euler); it yields by softening the target (``scale``).

    Parameters
    ----------
    ctrl : ControllerParams
        The law's parameters; reads ``m_d`` (kg m^2), ``c_d`` (N m s/rad), ``s_d`` (N m/rad), the
        target impedance M_d, C_d, S_d, and ``lengths`` (m) for J(q_m).
    dt : float
        The control period (s), the integration step.
    i : int
        The sample, the row of ``ref.f_des`` read.
    ref : Reference
        The desired trajectory; reads ``f_des`` (N+1, 2), the desired contact force F_d (N).
    meas : Measured
        This sample's measurements; reads ``q`` (q_m, rad) and ``f`` (F_m, N).
    state : numpy.ndarray
        (N_CONTROLLER_STATE,) the controller's state; ``e_c`` (rad) and ``e_c'`` (rad/s) at
        ``S_EC``, ``S_EDC`` advanced in place.
    scale : float
        The yield s, the factor on the target damping C_d and stiffness S_d.
    """
    q_m, f_m = meas.q, meas.f
    f_des = ref.f_des
    jtf0, jtf1 = jacobian_t_times(ctrl.lengths, q_m[0], q_m[1], f_des[i, 0] - f_m[0], f_des[i, 1] - f_m[1])
    for j in range(2):
        jtf = jtf0 if j == 0 else jtf1
        edd_c = (jtf - scale * ctrl.c_d[j] * state[S_EDC + j] - scale * ctrl.s_d[j] * state[S_EC + j]) / ctrl.m_d[j]
        state[S_EDC + j] += dt * edd_c
        state[S_EC + j] += dt * state[S_EDC + j]


@leaf
def force_term(ctrl, dt, i, ref, meas, state, learned, out, scale, inner):
    """``combined``, after eq. 5's term: ``-J^T F_m`` (``impedance.force_feedforward``),
    turned into assistance as it yields.

    Parameters
    ----------
    ctrl : ControllerParams
        The law's parameters; reads ``force_feedforward`` (the term is added only when true) and
        ``lengths`` (m) for J(q_m).
    dt : float
        The control period (s); not read by this term.
    i : int
        The sample; not read by this term.
    ref : Reference
        The desired trajectory; not read by this term.
    meas : Measured
        This sample's measurements; reads ``q`` (q_m, rad) and ``f`` (F_m, N).
    state : numpy.ndarray
        (N_CONTROLLER_STATE,) the controller's state; not read by this term.
    learned : Learned
        What earlier trials taught; not read by this term.
    out : LawOut
        ``out.tau`` (2,, N m) receives ``-(2s - 1) J^T F_m``, added.
    scale : float
        The yield s: the term is ``-(2s - 1) J^T F_m``, cancelling when free (s = 1).
    inner : float
        The factor on feedback; not read by this term.
    """
    if ctrl.force_feedforward:
        q_m, f_m = meas.q, meas.f
        jtf0, jtf1 = jacobian_t_times(ctrl.lengths, q_m[0], q_m[1], f_m[0], f_m[1])
        # cancel the measured force (2s - 1 = 1) when free; yielding fully, assist the
        # patient's push instead (2s - 1 -> -0.9), so the arm moves out of its way
        c = 2.0 * scale - 1.0
        out.tau[0] -= c * jtf0
        out.tau[1] -= c * jtf1


@leaf_inline
def theta_update_at(ctrl, phi, ed0, ed1, theta_prev, theta, i):
    """The update of eq. 5 at sample ``i``, with its robust variants:
    ``theta[i] = P[(1 - lambda) theta_prev[i] + Gamma phi^T e']`` (P the box projection, if on).

    Parameters
    ----------
    ctrl : ControllerParams
        The law's parameters; reads ``forgetting`` (lambda), ``gamma`` (Gamma, row-major) and
        ``gamma_diagonal``, ``project``, ``theta_min`` and ``theta_max``.
    phi : numpy.ndarray
        (2, m) phi at this sample.
    ed0, ed1 : float
        The velocity errors e' of joints 1 and 2 that drive the update (rad/s).
    theta_prev : numpy.ndarray
        (N+1, m) theta_{k-1}, read at row ``i``.
    theta : numpy.ndarray
        (N+1, m), receives theta_k(t_i) at row ``i``.
    i : int
        The sample.
    """
    m = theta.shape[1]
    keep = 1.0 - ctrl.forgetting
    for a in range(m):
        acc = keep * theta_prev[i, a]
        if ctrl.gamma_diagonal:
            acc += ctrl.gamma[a * m + a] * (phi[0, a] * ed0 + phi[1, a] * ed1)
        else:
            for b in range(m):
                acc += ctrl.gamma[a * m + b] * (phi[0, b] * ed0 + phi[1, b] * ed1)
        if ctrl.project:
            if acc > ctrl.theta_max[a]:
                acc = ctrl.theta_max[a]
            elif acc < ctrl.theta_min[a]:
                acc = ctrl.theta_min[a]
        theta[i, a] = acc


@kernel
def theta_update_between_trials(ctrl, q_m, qd_m, ed, theta, shift, out):
    """Previous-trial adaptive ILC: ``theta_{k+1}(t) = P[(1-lambda) theta_k(t) + Gamma phi^T e_k'](t + shift)``.

    The same update as eq. 5 (:func:`theta_update_at`), computed after trial k from its
    logs instead of inside the trial, with the error taken ``shift`` samples later: the
    look-ahead that lets learning see through an actuator's delay. The last ``shift`` samples
    reuse the final one.

    Parameters
    ----------
    ctrl : ControllerParams
        The law's parameters (regressor, switching function, Gamma, forgetting, projection).
    q_m : numpy.ndarray
        (N+1, 2) the angles psi is evaluated at (rad): measured, or the tracked reference.
    qd_m : numpy.ndarray
        (N+1, 2) the velocities psi is evaluated at (rad/s), likewise.
    ed : numpy.ndarray
        (N+1, 2) the velocity error the law used in trial k (rad/s).
    theta : numpy.ndarray
        (N+1, m) theta_k, what trial k ran on.
    shift : int
        The look-ahead, in samples (>= 0).
    out : numpy.ndarray
        (N+1, m), receives theta_{k+1}.
    """
    n = q_m.shape[0]
    m = theta.shape[1]
    phi = np.zeros((2, m))
    for i in range(n):
        j = i + shift
        if j > n - 1:
            j = n - 1
        phi_into(
            ctrl.regressor,
            ctrl.switching,
            ctrl.eps,
            q_m[j, 0],
            q_m[j, 1],
            qd_m[j, 0],
            qd_m[j, 1],
            ed[j, 0],
            ed[j, 1],
            phi,
        )
        # theta_k(t_i) is updated with the error at t_j = t_{i + shift}
        theta_update_at(ctrl, phi, ed[j, 0], ed[j, 1], theta, out, i)


@kernel
def regressor_series(regressor, q, qd, out):
    """psi(q(t_i), q'(t_i)) for every sample: ``out`` is (N+1, 2, m-1).

    Parameters
    ----------
    regressor : int
        The regressor's code in :data:`REGRESSORS`.
    q : numpy.ndarray
        (N+1, 2) joint angles (rad).
    qd : numpy.ndarray
        (N+1, 2) joint velocities (rad/s).
    out : numpy.ndarray
        (N+1, 2, m-1), receives psi at each sample.
    """
    scratch = np.zeros((2, out.shape[2] + 1))
    for i in range(q.shape[0]):
        psi_into(regressor, q[i, 0], q[i, 1], qd[i, 0], qd[i, 1], scratch)
        for r in range(2):
            for c in range(out.shape[2]):
                out[i, r, c] = scratch[r, c]


def n_theta(regressor_name: str) -> int:
    """m, the length of theta: the regressor's columns plus the switching column.

    Parameters
    ----------
    regressor_name : str
        A regressor's name, a key of :data:`REGRESSORS` (``"paper"``, ``"gravity"``, ``"none"``).

    Returns
    -------
    int
        m (5, 3 or 1).

    Raises
    ------
    KeyError
        For a name that is not in :data:`REGRESSORS`.
    """
    return REGRESSORS[regressor_name][1] + 1


control_step = _make_control_step()

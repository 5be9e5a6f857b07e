"""Pneumatic artificial muscles (eq. 3) and their valves.

Each joint has agonist/antagonist groups (docs/decisions.md): joint 1 four muscles (two
per side), joint 2 two (one per side), all on a moment arm ``r`` (0.58 m in the paper's
simulation section). A muscle's force for pressure P (bar):

* ``"linear"`` (eq. 3): ``F = -296 + 2000 P zeta`` (N), fitted at 4 bar and ``zeta = 0.08``;
  evaluated at the fit point's contraction ``zeta0`` (the paper gives no muscle length, so no
  angle dependence can be derived; eq. 3's force rising with contraction is a local fit,
  not a law to extrapolate).
* ``"tondu_lopez"`` (Tondu & Lopez 2000): ``F = k P ((1 - eps)^2 / (1 - eps_max)^2 - 1)``,
  falling with contraction and zero at ``eps_max`` (about 25 %); ``k`` is scaled so that it
  matches eq. 3 at 4 bar and 8 %. Contraction depends on the joint angle:
  ``eps = zeta0 +/- c (q - q_mid)`` (agonist +, antagonist -).

A muscle cannot push: negative force is zero. The valve pressure follows its command with a
dead time and a first-order lag: ``P' = (P_cmd(t - T_dead) - P) / T_lag``, command clipped to
``[0, P_max]``. The torque command is realised by inverting the force law for the agonist
group (both muscles of a group share one pressure); the antagonists are vented
(``antagonist = "vent"``, 0 bar), or, with ``antagonist = "precharge"``, held at the pressure
where they just carry no force (296/(2000 zeta0) = 1.85 bar for eq. 3): still no force, but
no 0 -> 1.85 bar dead band to cross through the valve's lag when the torque changes sign.

Lag compensation (on by default, controller side): the valve's first-order lag is inverted by
a lead-lag ``(T_lag s + 1)/(T_f s + 1)`` on the pressure command, so the pressure follows the
desired one with the short lag ``T_f`` (plus the dead time, which no filter removes) wherever
the valve range allows. Discretely ``y = a y + (1 - a) P_des``, ``P_cmd = y + (T_lag/T_f)(P_des - y)``,
``a = exp(-dt/T_f)``, then clipped to ``[0, P_max]``.

Pressure vector layout: ``[j1 flexor, j1 extensor, j2 flexor, j2 extensor]`` (bar).
"""

from __future__ import annotations

import numpy as np

from ..numerics.jit import leaf

IDEAL, PAM = 0, 1
ACTUATOR_CODES = {"ideal": IDEAL, "pam": PAM}
LINEAR, TONDU_LOPEZ = 0, 1
MUSCLE_CODES = {"linear": LINEAR, "tondu_lopez": TONDU_LOPEZ}

# Indices into the actuator vector.
(
    A_MODEL,
    A_R1,
    A_R2,
    A_N1,
    A_N2,
    A_ZETA0,
    A_C,
    A_QMID1,
    A_QMID2,
    A_EPSMAX,
    A_PMAX,
    A_TLAG,
    A_LEAD,
    A_LEAD_ALPHA,
    A_PRECHARGE,
) = range(15)
N_ACTUATOR_PARAMS = 15

EQ3_OFFSET = -296.0  # N
EQ3_GAIN = 2000.0  # N / (bar * unit contraction)


def tondu_lopez_gain(eps_max: float) -> float:
    """k (N/bar) so that Tondu-Lopez equals eq. 3 at 4 bar and 8 % contraction.

    Parameters
    ----------
    eps_max : float
        The muscle's maximum contraction ``eps_max`` (unit contraction, about 0.25), where its
        Tondu-Lopez force falls to zero.

    Returns
    -------
    float
        The gain ``k`` (N/bar) of ``F = k P ((1 - eps)^2 / (1 - eps_max)^2 - 1)``.
    """
    f_fit = EQ3_OFFSET + EQ3_GAIN * 4.0 * 0.08
    return f_fit / (4.0 * ((1 - 0.08) ** 2 / (1 - eps_max) ** 2 - 1.0))


@leaf
def _contraction(pa, joint, q, sign):
    return pa[A_ZETA0] + sign * pa[A_C] * (q[joint] - pa[A_QMID1 + joint])


@leaf
def muscle_force(pa, tl_gain, pressure, eps):
    """Force of one muscle (N, >= 0) at ``pressure`` (bar) and contraction ``eps``.

    Parameters
    ----------
    pa : numpy.ndarray or tuple of float
        (N_ACTUATOR_PARAMS,) actuator parameter vector (its ``A_*`` indices): the muscle model,
        the fit contraction ``zeta0`` and ``eps_max`` are read.
    tl_gain : float
        Tondu-Lopez gain ``k`` (N/bar), :func:`tondu_lopez_gain`.
    pressure : float
        The muscle's pressure P (bar).
    eps : float
        The muscle's contraction (unit contraction); the ``"linear"`` model (eq. 3) does not
        read it and uses ``zeta0``.

    Returns
    -------
    float
        The pulling force (N); a negative force of the law is returned as 0 (a muscle cannot push).
    """
    if pa[A_MODEL] == LINEAR:
        f = EQ3_OFFSET + EQ3_GAIN * pressure * pa[A_ZETA0]
    else:
        f = tl_gain * pressure * ((1.0 - eps) ** 2 / (1.0 - pa[A_EPSMAX]) ** 2 - 1.0)
    return f if f > 0.0 else 0.0


@leaf
def pam_torque(pa, tl_gain, p0, p1, p2, p3, q0, q1):
    """Joint torques (N m) produced by the pressures (bar) at joint angles ``q``, as a pair.

    Parameters
    ----------
    pa : numpy.ndarray or tuple of float
        (N_ACTUATOR_PARAMS,) actuator parameter vector (moment arms, muscles per side, the
        muscle model and its contraction law).
    tl_gain : float
        Tondu-Lopez gain ``k`` (N/bar), :func:`tondu_lopez_gain`.
    p0, p1, p2, p3 : float
        The four group pressures (bar): joint 1 flexor, joint 1 extensor, joint 2 flexor,
        joint 2 extensor.
    q0, q1 : float
        Joint angles q1, q2 (rad), which set each muscle's contraction.

    Returns
    -------
    tuple of float
        ``(tau1, tau2)`` (N m): per joint, muscles per side times moment arm times the flexor's
        force minus the extensor's.
    """
    q = (q0, q1)
    P = (p0, p1, p2, p3)
    out0 = 0.0
    out1 = 0.0
    for j in range(2):
        r = pa[A_R1 + j]
        n = pa[A_N1 + j]
        e_flex = pa[A_ZETA0] + pa[A_C] * (q[j] - pa[A_QMID1 + j])
        e_ext = pa[A_ZETA0] - pa[A_C] * (q[j] - pa[A_QMID1 + j])
        t = n * r * (muscle_force(pa, tl_gain, P[2 * j], e_flex) - muscle_force(pa, tl_gain, P[2 * j + 1], e_ext))
        if j == 0:
            out0 = t
        else:
            out1 = t
    return out0, out1


@leaf
def pam_torque_into(pa, tl_gain, P, q, out):
    """Joint torques (N m) produced by the pressures ``P`` (4,) at joint angles ``q``.

    Parameters
    ----------
    pa : numpy.ndarray or tuple of float
        (N_ACTUATOR_PARAMS,) actuator parameter vector.
    tl_gain : float
        Tondu-Lopez gain ``k`` (N/bar), :func:`tondu_lopez_gain`.
    P : numpy.ndarray
        (4,) group pressures (bar), ``[j1 flexor, j1 extensor, j2 flexor, j2 extensor]``.
    q : numpy.ndarray
        (2,) joint angles (rad).
    out : numpy.ndarray
        (2,) output: receives the joint torques (N m) of :func:`pam_torque`.
    """
    out[0], out[1] = pam_torque(pa, tl_gain, P[0], P[1], P[2], P[3], q[0], q[1])


@leaf
def pressure_for_force(pa, tl_gain, force, eps):
    """Inverse of :func:`muscle_force`: the pressure (bar) giving ``force`` (N >= 0), clipped to the valve.

    Parameters
    ----------
    pa : numpy.ndarray or tuple of float
        (N_ACTUATOR_PARAMS,) actuator parameter vector (the muscle model, ``zeta0``,
        ``eps_max`` and the valve's ``P_max`` are read).
    tl_gain : float
        Tondu-Lopez gain ``k`` (N/bar), :func:`tondu_lopez_gain`.
    force : float
        The muscle force wanted (N, >= 0).
    eps : float
        The muscle's contraction (unit contraction); not read by the ``"linear"`` model.

    Returns
    -------
    float
        The pressure (bar) in ``[0, P_max]``; ``P_max`` where the Tondu-Lopez law can give
        no force (contraction at or beyond ``eps_max``).
    """
    if pa[A_MODEL] == LINEAR:
        p = (force - EQ3_OFFSET) / (EQ3_GAIN * pa[A_ZETA0])
    else:
        shape = (1.0 - eps) ** 2 / (1.0 - pa[A_EPSMAX]) ** 2 - 1.0
        p = force / (tl_gain * shape) if shape > 1e-6 else pa[A_PMAX]
    if p < 0.0:
        return 0.0
    if p > pa[A_PMAX]:
        return pa[A_PMAX]
    return p


@leaf
def pam_command_into(pa, tl_gain, tau, q, out):
    """Valve pressure commands (4,) realising the torque ``tau`` (N m): agonists share one
    pressure; antagonists vented (0 bar) or precharged to their zero-force pressure.

    Parameters
    ----------
    pa : numpy.ndarray or tuple of float
        (N_ACTUATOR_PARAMS,) actuator parameter vector (``A_PRECHARGE`` > 0 precharges the
        antagonists).
    tl_gain : float
        Tondu-Lopez gain ``k`` (N/bar), :func:`tondu_lopez_gain`.
    tau : numpy.ndarray
        (2,) joint torques to realise (N m); its sign picks the agonist group of each joint.
    q : numpy.ndarray
        (2,) measured joint angles (rad), for the muscles' contraction.
    out : numpy.ndarray
        (4,) output: receives the pressures (bar), ``[j1 flexor, j1 extensor, j2 flexor,
        j2 extensor]``, each in ``[0, P_max]``.
    """
    for j in range(2):
        f = abs(tau[j]) / (pa[A_N1 + j] * pa[A_R1 + j])
        e_flex = _contraction(pa, j, q, 1.0)
        e_ext = _contraction(pa, j, q, -1.0)
        if tau[j] >= 0.0:
            out[2 * j] = pressure_for_force(pa, tl_gain, f, e_flex)
            out[2 * j + 1] = pressure_for_force(pa, tl_gain, 0.0, e_ext) if pa[A_PRECHARGE] > 0 else 0.0
        else:
            out[2 * j] = pressure_for_force(pa, tl_gain, 0.0, e_flex) if pa[A_PRECHARGE] > 0 else 0.0
            out[2 * j + 1] = pressure_for_force(pa, tl_gain, f, e_ext)


@leaf
def lead_compensate(pa, p_des, y, first, out):
    """Valve commands from desired pressures through the lag-inverting lead-lag.

    Parameters
    ----------
    pa : numpy.ndarray or tuple of float
        (N_ACTUATOR_PARAMS,) actuator parameter vector: ``A_LEAD`` = ``T_lag/T_f`` (0: no
        compensation, the commands are the desired pressures), ``A_LEAD_ALPHA`` =
        ``a = exp(-dt/T_f)`` and ``P_max``.
    p_des : numpy.ndarray
        (4,) desired pressures (bar).
    y : numpy.ndarray
        (4,) the lead-lag's state (bar), updated in place.
    first : bool
        The first period of the trial: the state starts at ``p_des`` (the command is then ``p_des``).
    out : numpy.ndarray
        (4,) output: receives the valve commands ``P_cmd`` (bar), clipped to ``[0, P_max]``.
    """
    for c in range(4):
        if pa[A_LEAD] <= 0.0:
            out[c] = p_des[c]
            continue
        if first:
            y[c] = p_des[c]
        else:
            y[c] = pa[A_LEAD_ALPHA] * y[c] + (1.0 - pa[A_LEAD_ALPHA]) * p_des[c]
        v = y[c] + pa[A_LEAD] * (p_des[c] - y[c])
        out[c] = 0.0 if v < 0.0 else (pa[A_PMAX] if v > pa[A_PMAX] else v)


def lag_step_response(t, t_lag: float, t_dead: float):
    """Analytic unit-step response of the valve model (for tests and docs).

    Parameters
    ----------
    t : array-like
        Times (s) after the step of the command.
    t_lag : float
        The valve's first-order time constant ``T_lag`` (s).
    t_dead : float
        The valve's dead time ``T_dead`` (s).

    Returns
    -------
    numpy.ndarray
        The pressure per unit of command step at each ``t``: 0 before ``T_dead``, then
        ``1 - exp(-(t - T_dead)/T_lag)``.
    """
    t = np.asarray(t, float)
    return np.where(t < t_dead, 0.0, 1.0 - np.exp(-(t - t_dead) / t_lag))

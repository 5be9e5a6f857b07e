"""Per-repetition assessment metrics of the kind rehabilitation studies report.

Movement smoothness

* :func:`sparc`: the spectral arc length of a speed profile (Balasubramanian et al. 2015).
* :func:`ldlj`: the log dimensionless jerk (Hogan & Sternad 2009; Balasubramanian et al. 2015).

Both compute what the authors' published Python code computes (``sparc`` and
``log_dimensionless_jerk2`` of ``scripts/smoothness.py`` in github.com/siva82kb/SPARC, the
repository that accompanies the 2015 paper). The tests compare them, to 1e-6, with the
authors' own package on PyPI, ``monalysa`` 0.2.1 (``monalysa.quality.smoothness``: its
``sparc`` is that code verbatim, its ``log_dimensionless_jerk`` the same computation
reorganised), on minimum-jerk, multi-sub-movement, tremor and noisy speed profiles at several
sampling rates; and with the values the reference code's own examples publish (SPARC -1.41403
and LDLJ -5.81636 for a Gaussian speed profile at 100 Hz).

Range, tracking and interaction

* :func:`range_of_motion`, :func:`tracking_error`, :func:`interaction_force`.

The limb's mechanics

* :func:`passive_impedance`: a per-joint least-squares fit of the torque the limb exerts,
  ``tau_j = -K_j (q_j - q0_j) - B_j qd_j``.
* :func:`spasticity_index`: the slope of the resistance left after the passive model against
  speed, above a threshold speed (the velocity-dependent resistance of Lance 1980).
* :func:`patient_work`: the work the patient's own torque does on the limb.

:func:`assess_repetition` gathers them into the plain-float summary a patient record stores.

Conventions: SI units and radians; joint arrays are ``(n, 2)`` with one row per sample;
``tau`` is the torque the limb exerts on the robot at each joint (N m), so a resisting limb
gives ``tau * qd < 0``.

References
----------
Balasubramanian S, Melendez-Calderon A, Roby-Brami A, Burdet E (2015). On the analysis of
movement smoothness. J NeuroEng Rehabil 12:112. doi:10.1186/s12984-015-0090-9

Hogan N, Sternad D (2009). Sensitivity of smoothness measures to movement duration,
amplitude, and arrests. J Mot Behav 41(6):529-534. doi:10.3200/35-09-004-RC

Lance JW (1980). Symposium synopsis. In: Feldman RG, Young RR, Koella WP (eds), Spasticity:
Disordered Motor Control. Year Book Medical, Chicago, pp 485-494.

Tardieu G, Shentoub S, Delarue R (1954). A la recherche d'une technique de mesure de la
spasticite. Rev Neurol (Paris) 91:143-144.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, NamedTuple

import numpy as np

if TYPE_CHECKING:
    from numpy.typing import ArrayLike

# data_type -> (order of the finite difference that gives jerk, power of the duration that
# makes the jerk integral dimensionless), as in the reference code
_LDLJ_SCALING = {"speed": (2, 3), "accl": (1, 1), "jerk": (0, -1)}


def _series(x: ArrayLike, name: str, func: str, min_len: int) -> np.ndarray:
    """``x`` as a finite 1-D float array of at least ``min_len`` samples, or a one-line ValueError."""
    a = np.asarray(x, dtype=float)
    if a.ndim != 1 or a.shape[0] < min_len:
        raise ValueError(f"{func}: {name} must be a 1-D array of at least {min_len} samples, got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{func}: {name} must be finite, got a NaN or an infinity")
    return a


def _joints(x: ArrayLike, name: str, func: str, min_len: int = 1) -> np.ndarray:
    """``x`` as a finite ``(n, 2)`` float array with ``n >= min_len``, or a one-line ValueError."""
    a = np.asarray(x, dtype=float)
    if a.ndim != 2 or a.shape[1] != 2 or a.shape[0] < min_len:
        raise ValueError(f"{func}: {name} must be an (n, 2) array with n >= {min_len}, got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{func}: {name} must be finite, got a NaN or an infinity")
    return a


def _same_length(func: str, **arrays: np.ndarray) -> None:
    lengths = {name: a.shape[0] for name, a in arrays.items()}
    if len(set(lengths.values())) > 1:
        listed = ", ".join(f"{k} {v}" for k, v in lengths.items())
        raise ValueError(f"{func}: {', '.join(lengths)} must have the same number of samples, got {listed}")


def _positive(x: float, name: str, func: str) -> float:
    v = float(x)
    if not (math.isfinite(v) and v > 0):
        raise ValueError(f"{func}: {name} must be > 0, got {x}")
    return v


def sparc(speed: ArrayLike, fs: float, padlevel: int = 4, fc: float = 10.0, amp_th: float = 0.05) -> float:
    """Spectral arc length (SPARC) of a movement's speed profile.

    The speed profile is zero-padded to ``2**(ceil(log2(n)) + padlevel)`` points; its Fourier
    magnitude spectrum, normalised by its maximum, is kept up to ``fc``, then cut after the last
    frequency at which it is at least ``amp_th``. SPARC is minus the arc length of that piece of
    spectrum, with frequency normalised by the piece's cut-off frequency ``f_c``::

        SPARC = -sum sqrt((df / f_c)**2 + diff(M)**2)

    A smooth movement has a narrow, monotonic spectrum and a short arc (SPARC near its maximum of
    about -1.4 for a single minimum-jerk movement); sub-movements, arrests and tremor add spectral
    lobes and lengthen it. Dimensionless: independent of the amplitude of ``speed`` exactly and of
    the movement's duration up to sampling.

    Parameters
    ----------
    speed : array_like, shape (n,)
        Speed profile of one movement, sampled uniformly (any unit; m/s or rad/s), ``n >= 3``.
        Meant for a non-negative speed (a norm of velocity); the profile should already be
        segmented to the movement and filtered.
    fs : float
        Sampling frequency (Hz), > 0.
    padlevel : int, optional
        Extra powers of two of zero padding, >= 0: sets the resolution of the spectrum.
    fc : float, optional
        Upper bound of the cut-off frequency (Hz), in ``(0, fs/2]``. The reference code does not
        check it against the Nyquist frequency and above ``fs/2`` would add the mirrored half of
        the two-sided spectrum to the arc; that input is refused here.
    amp_th : float, optional
        Amplitude threshold on the normalised spectrum that selects the cut-off, in ``(0, 1)``.

    Returns
    -------
    float
        SPARC (dimensionless, negative; closer to 0 is smoother).

    Raises
    ------
    ValueError
        On a malformed or identically zero ``speed``, a parameter out of its range, or a
        spectrum with no component within ``fc`` that reaches ``amp_th``.

    Notes
    -----
    As in the authors' published code (``sparc`` in ``scripts/smoothness.py`` of
    github.com/siva82kb/SPARC): the spectrum is compared with ``amp_th`` with ``>=``; the
    frequency grid is ``k fs / nfft``. The arc starts at 0 Hz as in the paper's definition (and
    the authors' MATLAB code); the Python reference starts it at the first bin that reaches
    ``amp_th``, which for a non-negative speed is the 0 Hz bin (``|V(0)| = sum v >= |V(f)|``),
    so the two agree on every speed profile.

    References
    ----------
    Balasubramanian S, Melendez-Calderon A, Roby-Brami A, Burdet E (2015). On the analysis of
    movement smoothness. J NeuroEng Rehabil 12:112, eq. 4 and "Code".
    """
    v = _series(speed, "speed", "sparc", 3)
    fs = _positive(fs, "fs", "sparc")
    if isinstance(padlevel, bool) or not isinstance(padlevel, (int, np.integer)) or padlevel < 0:
        raise ValueError(f"sparc: padlevel must be an integer >= 0, got {padlevel!r}")
    fc = float(fc)
    if not (0.0 < fc <= fs / 2):
        raise ValueError(f"sparc: fc must be in (0, fs/2] = (0, {fs / 2:g}] Hz, got {fc:g}")
    amp_th = float(amp_th)
    if not (0.0 < amp_th < 1.0):
        raise ValueError(f"sparc: amp_th must be in (0, 1), got {amp_th:g}")
    if not np.any(v):
        raise ValueError("sparc: speed must not be identically zero")

    # (n - 1).bit_length() is ceil(log2(n)) in integers, as the reference's float expression
    nfft = 2 ** ((v.shape[0] - 1).bit_length() + int(padlevel))
    # a real signal's two-sided spectrum is the one-sided one mirrored: same maximum, and
    # fc <= fs/2 never reaches the mirrored half
    mag = np.abs(np.fft.rfft(v, nfft))
    mag = mag / mag.max()
    f = np.arange(mag.shape[0]) * (fs / nfft)
    in_band = mag[f <= fc]
    above = np.flatnonzero(in_band >= amp_th)
    if above.size == 0:
        raise ValueError(f"sparc: no spectral component up to fc = {fc:g} Hz reaches amp_th = {amp_th:g}")
    last = int(above[-1])
    f_sel, m_sel = f[: last + 1], in_band[: last + 1]
    if last == 0:  # a band of one bin has no arc
        return 0.0
    f_cut = f_sel[-1] - f_sel[0]
    return float(-np.sum(np.sqrt((np.diff(f_sel) / f_cut) ** 2 + np.diff(m_sel) ** 2)))


def ldlj(speed: ArrayLike, fs: float, data_type: str = "speed") -> float:
    """Log dimensionless jerk (LDLJ) of a movement.

    ``LDLJ = -ln( T**p / peak**2 * sum(jerk**2) * dt )`` with ``dt = 1/fs``, the duration
    ``T = n dt`` (``n`` the number of samples, as in the reference code, not ``(n - 1) dt``),
    ``peak = max |x|`` of the given signal ``x``, and jerk obtained from ``x`` by finite
    differences:

    * ``data_type="speed"``: jerk ``np.diff(x, 2) * fs**2``, ``p = 3``;
    * ``data_type="accl"``: jerk ``np.diff(x, 1) * fs``, ``p = 1``;
    * ``data_type="jerk"``: jerk ``x``, ``p = -1``.

    The power ``p`` makes the argument of the logarithm dimensionless, so LDLJ does not depend
    on the movement's amplitude and, up to sampling, on its duration. Higher (closer to 0) is
    smoother.

    Parameters
    ----------
    speed : array_like, shape (n,)
        The movement's speed (m/s or rad/s), or its acceleration or jerk magnitude as
        ``data_type`` says, sampled uniformly, ``n >= 3``.
    fs : float
        Sampling frequency (Hz), > 0.
    data_type : {"speed", "accl", "jerk"}, optional
        What ``speed`` holds.

    Returns
    -------
    float
        LDLJ (dimensionless). ``inf`` when the jerk is identically zero (e.g. a constant speed).

    Raises
    ------
    ValueError
        On a malformed or identically zero signal, ``fs <= 0`` or an unknown ``data_type``.

    Notes
    -----
    The same computation as ``log_dimensionless_jerk2`` in ``scripts/smoothness.py`` of
    github.com/siva82kb/SPARC (Balasubramanian et al. 2015), evaluated as a sum of logarithms
    so that long or fast-sampled signals do not overflow ``T**p``.

    References
    ----------
    Hogan N, Sternad D (2009). Sensitivity of smoothness measures to movement duration,
    amplitude, and arrests. J Mot Behav 41(6):529-534.

    Balasubramanian S, Melendez-Calderon A, Roby-Brami A, Burdet E (2015). On the analysis of
    movement smoothness. J NeuroEng Rehabil 12:112, eq. 2.
    """
    if data_type not in _LDLJ_SCALING:
        raise ValueError(f"ldlj: data_type must be one of 'speed', 'accl', 'jerk', got {data_type!r}")
    x = _series(speed, "speed", "ldlj", 3)
    fs = _positive(fs, "fs", "ldlj")
    peak = float(np.max(np.abs(x)))
    if peak == 0.0:
        raise ValueError("ldlj: speed must not be identically zero")
    order, power = _LDLJ_SCALING[data_type]
    dt = 1.0 / fs
    jerk = np.diff(x, order) / dt**order if order else x
    cost = float(np.sum(jerk**2)) * dt
    if cost == 0.0:
        return math.inf
    duration = x.shape[0] * dt
    return -(power * math.log(duration) - 2.0 * math.log(peak) + math.log(cost))


def range_of_motion(q: ArrayLike) -> np.ndarray:
    """Range of motion of each joint over a repetition.

    Parameters
    ----------
    q : array_like, shape (n, 2)
        Joint angles (rad), ``n >= 1``.

    Returns
    -------
    numpy.ndarray, shape (2,)
        ``max(q_j) - min(q_j)`` per joint (rad).
    """
    a = _joints(q, "q", "range_of_motion")
    return np.ptp(a, axis=0)


def tracking_error(q: ArrayLike, q_des: ArrayLike) -> dict[str, np.ndarray]:
    """RMS and peak of the tracking error ``e = q_des - q`` per joint.

    Parameters
    ----------
    q : array_like, shape (n, 2)
        Measured (or simulated) joint angles (rad), ``n >= 1``.
    q_des : array_like, shape (n, 2)
        Desired joint angles at the same instants (rad).

    Returns
    -------
    dict
        ``"rms"``: ``sqrt(mean(e_j**2))`` (2,) rad; ``"max"``: ``max |e_j|`` (2,) rad.
    """
    a = _joints(q, "q", "tracking_error")
    d = _joints(q_des, "q_des", "tracking_error")
    _same_length("tracking_error", q=a, q_des=d)
    e = d - a
    return {"rms": np.sqrt(np.mean(e**2, axis=0)), "max": np.max(np.abs(e), axis=0)}


def interaction_force(force: ArrayLike) -> dict[str, float]:
    """Peak and RMS of the magnitude of the interaction force.

    Parameters
    ----------
    force : array_like, shape (n, 2)
        Force between the robot and the limb, ``(f_x, f_y)`` components (N), ``n >= 1``.

    Returns
    -------
    dict
        ``"peak"``: ``max |f|`` (N); ``"rms"``: ``sqrt(mean(|f|**2))`` (N), with
        ``|f| = sqrt(f_x**2 + f_y**2)``.
    """
    f = _joints(force, "force", "interaction_force")
    mag = np.hypot(f[:, 0], f[:, 1])
    return {"peak": float(mag.max()), "rms": float(np.sqrt(np.mean(mag**2)))}


class PassiveImpedance(NamedTuple):
    """Per-joint passive stiffness and damping of the limb, from :func:`passive_impedance`.

    The model is ``tau_j = -K_j (q_j - q0_j) - B_j qd_j``, ``tau`` the torque the limb exerts.
    """

    stiffness: np.ndarray
    """``K`` (2,) N m/rad."""
    damping: np.ndarray
    """``B`` (2,) N m s/rad."""
    rest: np.ndarray
    """``q0`` (2,) rad; NaN where it was estimated and ``K`` is zero (no rest angle to find)."""
    r2: np.ndarray
    """Coefficient of determination of each joint's fit (2,); NaN where ``tau`` is constant."""
    inertia: np.ndarray | None = None
    """``I`` (2,) kg m^2, the limb's inertia about each joint, when the fit was given ``qdd``."""

    def torque(self, q: ArrayLike, qd: ArrayLike) -> np.ndarray:
        """The model's torque ``-K (q - q0) - B qd`` at angles ``q`` and velocities ``qd``.

        A joint whose ``q0`` is NaN (``K = 0``) contributes ``-B qd`` only.

        Parameters
        ----------
        q : array_like, shape (n, 2)
            Joint angles (rad).
        qd : array_like, shape (n, 2)
            Joint velocities (rad/s).

        Returns
        -------
        numpy.ndarray, shape (n, 2)
            The torque the limb exerts (N m), without the inertia term.

        Raises
        ------
        ValueError
            On malformed input, or ``q`` and ``qd`` of different lengths.
        """
        a = _joints(q, "q", "PassiveImpedance.torque")
        v = _joints(qd, "qd", "PassiveImpedance.torque")
        _same_length("PassiveImpedance.torque", q=a, qd=v)
        elastic = np.where(self.stiffness == 0.0, 0.0, -self.stiffness * (a - np.nan_to_num(self.rest)))
        return elastic - self.damping * v


def passive_impedance(
    q: ArrayLike, qd: ArrayLike, tau: ArrayLike, rest: ArrayLike | None = None, qdd: ArrayLike | None = None
) -> PassiveImpedance:
    """Least-squares fit of the limb's passive stiffness, damping and rest angle, per joint.

    Fits ``tau_j = -K_j (q_j - q0_j) - B_j qd_j`` to each joint's samples with
    :func:`numpy.linalg.lstsq`. With ``rest`` given, the regressors are ``-(q_j - q0_j)`` and
    ``-qd_j``; with ``rest=None`` the model is rewritten ``tau_j = -K_j q_j - B_j qd_j + c_j``
    (a constant), and the rest angle follows as ``q0_j = c_j / K_j``. Each joint is fitted on
    its own: the cross-joint (biarticular) coupling of the limb is not modelled.

    The data should come from passive movements (the patient relaxed, the robot moving the limb
    slowly enough that no stretch reflex is triggered) so that the torque is the passive one.

    Parameters
    ----------
    q : array_like, shape (n, 2)
        Joint angles (rad).
    qd : array_like, shape (n, 2)
        Joint velocities (rad/s).
    tau : array_like, shape (n, 2)
        Torque the limb exerts at each joint (N m).
    rest : array_like, shape (2,), optional
        Known rest angles ``q0`` (rad); estimated through the constant when None.
    qdd : array_like, shape (n, 2), optional
        Joint accelerations (rad/s^2): the model then has the limb's inertia too,
        ``tau_j = -K_j (q_j - q0_j) - B_j qd_j - I_j qdd_j``, so that moves brisk enough for the
        limb's inertia to matter do not bias K and B (a limb of 0.25 kg m^2 at 5 rad/s^2 resists
        with 1.25 N m, half of what 5 N m/rad does at 0.5 rad).

    Returns
    -------
    PassiveImpedance
        ``stiffness`` (2,) N m/rad, ``damping`` (2,) N m s/rad, ``rest`` (2,) rad and ``r2``
        (2,): ``1 - SS_res / SS_tot`` with ``SS_tot`` about the mean of ``tau_j`` (so it can
        be negative for a fit without a constant that does worse than the mean).

    Raises
    ------
    ValueError
        On malformed input, too few samples (3 with the constant, 2 without), or motion that
        does not identify the parameters (e.g. a joint held still: ``q`` and the constant are
        then collinear).
    """
    func = "passive_impedance"
    with_const = rest is None
    n_par = (3 if with_const else 2) + (qdd is not None)
    a = _joints(q, "q", func, n_par)
    v = _joints(qd, "qd", func, n_par)
    t = _joints(tau, "tau", func, n_par)
    _same_length(func, q=a, qd=v, tau=t)
    acc = None
    if qdd is not None:
        acc = _joints(qdd, "qdd", func, n_par)
        _same_length(func, q=a, qdd=acc)
    if rest is None:
        q0 = np.zeros(2)
    else:
        q0 = np.asarray(rest, dtype=float)
        if q0.shape != (2,) or not np.all(np.isfinite(q0)):
            raise ValueError(f"{func}: rest must be 2 finite angles (rad), got {rest!r}")

    stiffness, damping, rest_out, r2 = np.empty(2), np.empty(2), q0.copy(), np.empty(2)
    inertia = np.empty(2) if acc is not None else None
    for j in range(2):
        cols = [-(a[:, j] - q0[j]), -v[:, j]]
        if with_const:
            cols.append(np.ones(a.shape[0]))
        if acc is not None:
            cols.append(-acc[:, j])
        x = np.column_stack(cols)
        # scale the columns to unit norm so that the rank test compares like with like
        norms = np.linalg.norm(x, axis=0)
        if np.any(norms == 0.0):
            raise ValueError(f"{func}: q and qd of joint {j} must vary for K and B to be identified")
        coef, _, rank, _ = np.linalg.lstsq(x / norms, t[:, j], rcond=None)
        if rank < n_par:
            raise ValueError(f"{func}: q and qd of joint {j} must vary for K and B to be identified")
        coef = coef / norms
        stiffness[j], damping[j] = coef[0], coef[1]
        if with_const:
            rest_out[j] = coef[2] / coef[0] if coef[0] != 0.0 else np.nan
        if inertia is not None:
            inertia[j] = coef[-1]
        resid = t[:, j] - x @ coef
        ss_tot = float(np.sum((t[:, j] - t[:, j].mean()) ** 2))
        r2[j] = 1.0 - float(np.sum(resid**2)) / ss_tot if ss_tot > 0.0 else np.nan
    return PassiveImpedance(stiffness=stiffness, damping=damping, rest=rest_out, r2=r2, inertia=inertia)


def spasticity_index(
    qd: ArrayLike, tau: ArrayLike, stiffness_fit: ArrayLike | None = None, threshold: float | None = None
) -> float:
    """Velocity-dependent resistance of one joint: the slope of resistance against speed.

    Spasticity is "a velocity-dependent increase in tonic stretch reflexes" (Lance 1980): the
    faster the joint is stretched beyond a threshold speed, the more the muscles resist, on top
    of the passive visco-elastic resistance. The clinical Tardieu scale probes it by stretching
    at slow and fast speeds (Tardieu et al. 1954). This index measures it from a recording:

    1. the residual torque ``tau_res = tau - stiffness_fit`` (the passive model removed);
    2. the resistance it opposes to the motion, ``r = -tau_res * sign(qd)`` (N m, > 0 when
       resisting);
    3. the least-squares line ``r = a + S |qd|`` over the samples with ``|qd| > threshold``.

    The index is the slope ``S`` (N m s/rad): 0 for a limb with only the passive resistance
    removed in step 1, and for an extra term ``S (|qd| - threshold)`` above the threshold it is
    ``S``. Without ``stiffness_fit`` nothing is removed and ``S`` includes the passive damping.

    Parameters
    ----------
    qd : array_like, shape (n,)
        Velocity of the joint (rad/s), ``n >= 1``.
    tau : array_like, shape (n,)
        Torque the limb exerts at that joint (N m).
    stiffness_fit : array_like, shape (n,), optional
        The passive torque to remove (N m) at the same samples, e.g.
        ``fit.torque(q, qd)[:, j]`` of a :class:`PassiveImpedance` fitted on slow passive
        movements. None: ``tau`` is taken as the resistance beyond the passive model already.
    threshold : float, optional
        Speed above which the resistance is examined (rad/s), >= 0: the reflex threshold (the
        Tardieu "angle of catch" speed) when known. None: 10 % of the peak ``|qd|``, which
        leaves out the near-static samples whose direction of motion, and so the sign of the
        resistance, is ill-defined.

    Returns
    -------
    float
        ``S`` (N m s/rad); 0.0 when fewer than two distinct speeds lie above the threshold (no
        sample above it, or a slope that the samples cannot define).

    References
    ----------
    Lance JW (1980). Symposium synopsis. In: Feldman RG, Young RR, Koella WP (eds),
    Spasticity: Disordered Motor Control. Year Book Medical, Chicago, pp 485-494.

    Tardieu G, Shentoub S, Delarue R (1954). A la recherche d'une technique de mesure de la
    spasticite. Rev Neurol (Paris) 91:143-144.
    """
    func = "spasticity_index"
    v = _series(qd, "qd", func, 1)
    t = _series(tau, "tau", func, 1)
    _same_length(func, qd=v, tau=t)
    if stiffness_fit is not None:
        passive = _series(stiffness_fit, "stiffness_fit", func, 1)
        _same_length(func, qd=v, stiffness_fit=passive)
        t = t - passive
    speed = np.abs(v)
    if threshold is None:
        th = 0.1 * float(speed.max())
    else:
        th = float(threshold)
        if not (math.isfinite(th) and th >= 0.0):
            raise ValueError(f"{func}: threshold must be >= 0 rad/s, got {threshold}")
    sel = speed > th
    s = speed[sel]
    if s.size < 2 or np.ptp(s) == 0.0:
        return 0.0
    r = -t[sel] * np.sign(v[sel])
    x = np.column_stack([np.ones(s.size), s])
    coef = np.linalg.lstsq(x, r, rcond=None)[0]
    return float(coef[1])


class StretchReflex(NamedTuple):
    """A velocity-dependent catch fitted by :func:`spasticity_hinge`, per joint."""

    gain: np.ndarray
    """``k_s`` (2,) N m s/rad: the extra resistance per rad/s of stretch speed above the threshold."""
    threshold: np.ndarray
    """``v_th`` (2,) rad/s: the stretch speed the catch starts at (NaN where no catch was found)."""
    r2: np.ndarray
    """Coefficient of determination of each joint's fit (2,)."""


def spasticity_hinge(qd: ArrayLike, tau_residual: ArrayLike, thresholds: ArrayLike | None = None) -> StretchReflex:
    """The stretch reflex as a hinge: ``tau_res_j = -k_j max(|qd_j| - v_j, 0) sgn(qd_j)``, per joint.

    ``tau_residual`` is the torque the limb exerts (N m) with its passive model taken off (the
    stiffness, damping and inertia of :func:`passive_impedance`): what is left of a fast stretch
    is the velocity-dependent catch of a spastic muscle (Lance 1980), zero below a threshold
    speed and rising with the speed above it (the Tardieu scale's fast stretch, Tardieu 1954;
    Gracies et al. 2010). For each candidate threshold (``thresholds``, rad/s; default 0 to
    the peak speed in 50 steps) the gain is the least-squares slope through the origin of the
    hinge; the threshold and gain of the best fit are kept. A joint whose best gain is not
    positive has no catch: gain 0, threshold NaN.

    Parameters
    ----------
    qd : array_like, shape (n, 2)
        Joint velocities (rad/s) of fast stretches.
    tau_residual : array_like, shape (n, 2)
        The limb's torque less its passive model (N m).
    thresholds : array_like, optional
        Candidate thresholds (rad/s), >= 0.

    Returns
    -------
    StretchReflex
        ``gain`` (2,) N m s/rad, ``threshold`` (2,) rad/s and ``r2`` (2,).
    """
    func = "spasticity_hinge"
    v = _joints(qd, "qd", func, 2)
    t = _joints(tau_residual, "tau_residual", func, 2)
    _same_length(func, qd=v, tau_residual=t)
    gain, threshold, r2 = np.zeros(2), np.full(2, np.nan), np.full(2, np.nan)
    for j in range(2):
        speed = np.abs(v[:, j])
        cands = (
            np.linspace(0.0, float(speed.max()), 51)[:-1] if thresholds is None else np.asarray(thresholds, dtype=float)
        )
        if np.any(cands < 0) or not np.all(np.isfinite(cands)):
            raise ValueError(f"{func}: thresholds must be finite and >= 0 (rad/s), got {thresholds!r}")
        best = (np.inf, 0.0, np.nan)
        for vth in cands:
            x = -np.maximum(speed - vth, 0.0) * np.sign(v[:, j])
            xx = float(x @ x)
            if xx == 0.0:
                continue
            k = float(x @ t[:, j]) / xx
            sse = float(np.sum((t[:, j] - k * x) ** 2))
            if sse < best[0]:
                best = (sse, k, float(vth))
        sse, k, vth = best
        ss_tot = float(np.sum((t[:, j] - t[:, j].mean()) ** 2))
        if k > 0:
            gain[j], threshold[j] = k, vth
            r2[j] = 1.0 - sse / ss_tot if ss_tot > 0 else np.nan
    return StretchReflex(gain=gain, threshold=threshold, r2=r2)


def patient_work(tau_patient: ArrayLike, qd: ArrayLike, dt: float) -> np.ndarray:
    """Work done by the patient's own torque on the limb, per joint.

    ``W_j = integral tau_j qd_j dt`` by the trapezoidal rule on a uniform grid. Positive when
    the patient drives the motion (active participation), negative when resisting it.

    Parameters
    ----------
    tau_patient : array_like, shape (n, 2)
        Torque the patient's muscles apply at each joint (N m), ``n >= 2``.
    qd : array_like, shape (n, 2)
        Joint velocities at the same instants (rad/s).
    dt : float
        Sampling interval (s), > 0.

    Returns
    -------
    numpy.ndarray, shape (2,)
        Work per joint (J).
    """
    func = "patient_work"
    t = _joints(tau_patient, "tau_patient", func, 2)
    v = _joints(qd, "qd", func, 2)
    _same_length(func, tau_patient=t, qd=v)
    dt = _positive(dt, "dt", func)
    return np.trapezoid(t * v, dx=dt, axis=0)


def assess_repetition(
    t: ArrayLike,
    q: ArrayLike,
    qd: ArrayLike,
    q_des: ArrayLike,
    force: ArrayLike | None = None,
    tau_patient: ArrayLike | None = None,
    fs: float | None = None,
) -> dict[str, float | list[float]]:
    """The per-repetition summary a patient record stores, as plain floats and lists.

    Smoothness (``sparc``, ``ldlj``) is computed on the joint-space speed
    ``sqrt(qd_1**2 + qd_2**2)`` (rad/s): it needs no link lengths or end-point kinematics, both
    joint velocities share a unit, and both measures are dimensionless, so the speed's unit
    and scale do not matter. It is not the hand's speed: a movement smooth at the hand can
    have a less smooth joint-space speed, so compare it across repetitions of the same task,
    not with end-point values from the literature.

    Parameters
    ----------
    t : array_like, shape (n,)
        Sample times (s), strictly increasing, ``n >= 3``. The samples are taken as uniform.
    q, qd, q_des : array_like, shape (n, 2)
        Joint angles (rad), velocities (rad/s) and desired angles (rad).
    force : array_like, shape (n, 2), optional
        Interaction force ``(f_x, f_y)`` (N).
    tau_patient : array_like, shape (n, 2), optional
        The patient's own joint torque (N m).
    fs : float, optional
        Sampling frequency (Hz); None: the mean rate ``(n - 1) / (t[-1] - t[0])``.

    Returns
    -------
    dict
        ``rom``, ``rms_error``, ``max_error``: lists of 2 (rad); ``peak_force``, ``rms_force``
        (N) when ``force`` is given; ``sparc`` (with ``fc = min(10 Hz, fs/2)``) and ``ldlj``
        of the joint-space speed, NaN when the joints do not move; ``patient_work`` list of 2
        (J) when ``tau_patient`` is given.
    """
    func = "assess_repetition"
    time = _series(t, "t", func, 3)
    if np.any(np.diff(time) <= 0.0):
        raise ValueError(f"{func}: t must be strictly increasing")
    a = _joints(q, "q", func)
    v = _joints(qd, "qd", func)
    d = _joints(q_des, "q_des", func)
    _same_length(func, t=time, q=a, qd=v, q_des=d)
    rate = (time.shape[0] - 1) / (time[-1] - time[0]) if fs is None else _positive(fs, "fs", func)

    err = tracking_error(a, d)
    out: dict[str, float | list[float]] = {
        "rom": range_of_motion(a).tolist(),
        "rms_error": err["rms"].tolist(),
        "max_error": err["max"].tolist(),
    }
    if force is not None:
        f = _joints(force, "force", func)
        _same_length(func, t=time, force=f)
        inter = interaction_force(f)
        out["peak_force"], out["rms_force"] = inter["peak"], inter["rms"]
    speed = np.hypot(v[:, 0], v[:, 1])
    if np.any(speed):
        out["sparc"] = sparc(speed, rate, fc=min(10.0, rate / 2))
        out["ldlj"] = ldlj(speed, rate)
    else:  # no movement: smoothness is undefined, and the rest of the record still holds
        out["sparc"] = out["ldlj"] = math.nan
    if tau_patient is not None:
        tp = _joints(tau_patient, "tau_patient", func)
        _same_length(func, t=time, tau_patient=tp)
        out["patient_work"] = patient_work(tp, v, 1.0 / rate).tolist()
    return out

"""The control laws the package knows, by name, in one place.

The configuration (``controller.kind``), the compiled dispatch of
:func:`rehab_ilc.control.laws.control_step`, the learning step between trials and the stability
check all read this registry; adding a law is one :func:`register` call here and its compiled
step. A law is a :class:`Law`:

* its **parameters**: the ``[controller]`` keys its step and learning read (documented with the
  law; the compiled step receives them all as :data:`~rehab_ilc.control.laws.ControllerParams`);
* its **state**: the controller's own state every law shares (PID integrator, the impedance
  filter's ``e_c, e_c'``, the yield: ``laws.S_*``) plus ``state`` named entries of its own,
  from ``laws.S_OWN`` on, kept from period to period and reset at each trial;
* its **step**, what :func:`~rehab_ilc.control.laws.control_step` runs once per control
  period: every law tracks a reference with PD feedback, ``tau = s (K_P e + K_D e')`` (errors
  against ``q_d - e_c``, pushing less by the yield ``s`` above the yield force), and adds its
  own **terms**, each a compiled ``term(ctrl, dt, i, ref, meas, state, learned, out, scale,
  inner)`` that adds to ``out.tau`` (laws that share a term share its compiled code); a law
  may also move the reference first (``reference``, a compiled ``hook(ctrl, dt, i, ref, meas,
  state, scale)``: the combined law's admittance) and keep its PD loop stiff while it yields
  (``stiff_inner``);
* its **learning** between trials: ``"nothing"``, ``"feedforward"`` (the PID-type update of the
  feedforward ``u_ff`` it adds, with the gains ``learning_gains`` picks from the config) or
  ``"theta"`` (eq. 5's theta, updated in the trial or between trials).

This module imports nothing heavy: the configuration validates ``controller.kind`` against it.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from ..io.config import ControllerConfig

LEARNS = ("nothing", "feedforward", "theta")


@dataclass(frozen=True)
class Law:
    """A control law as the package runs it (see the module's docstring).

    Attributes
    ----------
    name : str
        The law's name, what ``controller.kind`` selects.
    terms : tuple of str
        ``"module:function"`` of each compiled term added to the PD tracking, in order.
    summary : str
        One line: what it does.
    learns : str
        What it learns between trials, one of ``LEARNS``: ``"nothing"`` (the default),
        ``"feedforward"`` or ``"theta"``.
    reference : str or None
        ``"module:function"``: its compiled hook that moves the reference; None for none.
    stiff_inner : bool
        The PD tracking does not yield (the law yields otherwise).
    learning_gains : callable or None
        ``learning_gains(c)``: the ``(l_p, l_i, l_d)`` of the feedforward update from the
        ``[controller]`` section ``c``; None: ``controller.l_p``, ``l_i``, ``l_d``.
    state : tuple of str
        The names of its own state entries.
    needs_patient : bool
        It acts on the contact force: ``patient.enabled`` must be true.
    """

    name: str  # controller.kind
    terms: tuple[str, ...]  # "module:function" of each compiled term added to the PD tracking, in order
    summary: str  # one line: what it does
    learns: str = "nothing"  # one of LEARNS
    reference: str | None = None  # "module:function": its compiled hook that moves the reference
    stiff_inner: bool = False  # the PD tracking does not yield (the law yields otherwise)
    # (l_p, l_i, l_d) of the feedforward update, from the [controller] section; the default
    # is controller.l_p, l_i, l_d
    learning_gains: Callable | None = None
    state: tuple[str, ...] = ()  # names of its own state entries
    needs_patient: bool = False  # it acts on the contact force: patient.enabled must be true

    def gains(self, c: ControllerConfig) -> tuple:
        """The feedforward update's ``(l_p, l_i, l_d)`` from the ``[controller]`` section ``c``.

        Parameters
        ----------
        c : ControllerConfig
            The configuration's ``[controller]`` section.

        Returns
        -------
        tuple
            ``(l_p, l_i, l_d)``, the learning gains L_P, L_I, L_D, a pair (one per joint) each.
        """
        return self.learning_gains(c) if self.learning_gains is not None else (c.l_p, c.l_i, c.l_d)


LAWS: dict[str, Law] = {}


def register(law: Law) -> Law:
    """Add ``law`` under its name (its code is its place in the registry). Before
    :mod:`rehab_ilc.control.laws` is imported: its dispatch is generated then.

    Parameters
    ----------
    law : Law
        The law to add.

    Returns
    -------
    Law
        ``law`` itself.

    Raises
    ------
    RuntimeError
        When :mod:`rehab_ilc.control.laws` has been imported already.
    ValueError
        When ``law.learns`` is not one of ``LEARNS``, or a law of that name is registered
        already.
    """
    import sys

    if hasattr(sys.modules.get("rehab_ilc.control.laws"), "control_step"):
        raise RuntimeError(
            f"register({law.name!r}): laws must be registered before rehab_ilc.control.laws is "
            "imported (its dispatch is generated at import)"
        )
    if law.learns not in LEARNS:
        raise ValueError(f"Law.learns: one of {', '.join(LEARNS)}, got {law.learns!r}")
    if law.name in LAWS:
        raise ValueError(f"a law named {law.name!r} is registered already")
    LAWS[law.name] = law
    return law


def get(name: str) -> Law:
    """The law called ``name``; KeyError naming the registered ones otherwise.

    Parameters
    ----------
    name : str
        The law's name, a ``controller.kind``.

    Returns
    -------
    Law
        The registered law.

    Raises
    ------
    KeyError
        When no law of that name is registered; the message names the registered ones.
    """
    try:
        return LAWS[name]
    except KeyError:
        raise KeyError(f"controller.kind: one of {', '.join(LAWS)}, got {name!r}") from None


def code(name: str) -> int:
    """The integer the compiled dispatch knows ``name`` by.

    Parameters
    ----------
    name : str
        The law's name, a ``controller.kind``.

    Returns
    -------
    int
        The law's code: its place in the registry, from 0.

    Raises
    ------
    KeyError
        When no law of that name is registered.
    """
    return list(LAWS).index(get(name).name)


register(Law("pd", (), "tau = K_P e + K_D e'"))
register(Law("pid", ("rehab_ilc.control.laws:pid_term",), "tau = K_P e + K_I int e + K_D e'"))
register(
    Law(
        "pid_ilc",
        ("rehab_ilc.control.laws:feedforward_term",),
        "tau = K_P e + K_D e' + u_k(t); u_{k+1} = Q[u_k + L_P e_k + L_I int e_k + L_D e_k'] (PID-type ILC)",
        learns="feedforward",
    )
)
register(
    Law(
        "ailc",
        ("rehab_ilc.control.laws:adaptive_term",),
        "eq. 5: tau = K_P e + K_D e' + phi theta_k, theta_k = theta_{k-1} + Gamma phi^T e' (adaptive ILC)",
        learns="theta",
    )
)
register(
    Law(
        "combined",
        ("rehab_ilc.control.laws:adaptive_term", "rehab_ilc.control.laws:force_term"),
        "Figure 4: eq. 4's target impedance as an admittance around eq. 5",
        learns="theta",
        reference="rehab_ilc.control.laws:admittance_reference",
        stiff_inner=True,
        needs_patient=True,
    )
)
# D-type ILC (Arimoto, Kawamura & Miyazaki 1984, the first ILC): the PID-type law,
# learning from the velocity error alone, u_{k+1}(t) = Q[u_k(t) + L_D e_k'(t + d)]. A P-type
# update on the angle alone contracts only as |1 - L_P dt^2 / (2 M)| per trial (the input
# reaches the angle through two integrations), so it needs gains near M / dt^2 and grows
# large transients first; on the velocity the first Markov parameter is dt / M
register(
    Law(
        "d_ilc",
        ("rehab_ilc.control.laws:feedforward_term",),
        "tau = K_P e + K_D e' + u_k(t); u_{k+1} = Q[u_k + L_D e_k'] (D-type ILC)",
        learns="feedforward",
        learning_gains=lambda c: ((0.0, 0.0), (0.0, 0.0), c.l_d),
    )
)

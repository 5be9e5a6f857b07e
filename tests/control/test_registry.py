"""The law registry: the configuration, the compiled dispatch and the learning step follow it,
a law added in one place runs end to end, and the D-type ILC it carries behaves as theory says."""

import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from rehab_ilc.control import registry
from rehab_ilc.io.config import ConfigError, load_config


def test_every_registered_law_is_a_valid_kind_and_nothing_else_is():
    for name in registry.LAWS:
        assert (
            load_config(
                preset="paper",
                overrides=[f"controller.kind='{name}'"]
                + (["patient.enabled=true"] if registry.get(name).needs_patient else []),
            ).controller.kind
            == name
        )
    with pytest.raises(
        ConfigError, match=r"controller\.kind: .*one of pd, pid, pid_ilc, ailc, combined, d_ilc.*'bogus'"
    ):
        load_config(preset="paper", overrides=["controller.kind='bogus'"])


def test_the_dispatch_is_generated_from_the_registry():
    from rehab_ilc.control import laws

    src = laws._dispatch_source()
    lines = src.splitlines()
    for name, law in registry.LAWS.items():
        for term in law.terms:  # each term is called under a branch that names this law's code
            at = next(n for n, line in enumerate(lines) if laws._name(term) in line)
            assert f"ctrl.kind == {laws.KIND_CODES[name]}" in lines[at - 1]
    # laws sharing a term share its branch: each term is compiled once
    for term in ("feedforward_term", "adaptive_term"):
        assert src.count(laws._name(f"rehab_ilc.control.laws:{term}")) == 1
    assert list(laws.KIND_CODES) == list(registry.LAWS)


def test_registering_after_the_laws_are_compiled_is_refused():
    import rehab_ilc.control.laws  # noqa: F401  (the dispatch exists)

    with pytest.raises(RuntimeError, match="before rehab_ilc.control.laws is imported"):
        registry.register(registry.Law("late", (), "too late"))
    assert "late" not in registry.LAWS


def _session(kind, *over):
    from rehab_ilc.simulation.session import simulate

    cfg = load_config(
        preset="robust",
        overrides=[f"controller.kind='{kind}'", "simulation.iterations=12", "simulation.keep_trials='none'", *over],
    )
    return simulate(cfg)


def test_d_type_ilc_is_the_pid_type_law_learning_from_the_velocity_error_alone():
    """``d_ilc`` runs the PID-type law's step with the update ``u_{k+1} = u_k + L_D e_k'(t+d)``:
    bit for bit ``pid_ilc`` with ``L_P = L_I = 0``, and not ``pid_ilc`` with its own L_P."""
    d = _session("d_ilc").iterations
    pid0 = _session("pid_ilc", "controller.l_p=[0.0, 0.0]", "controller.l_i=[0.0, 0.0]").iterations
    pid = _session("pid_ilc").iterations
    assert len(d) == 12
    assert [it["rms_error"] for it in d] == [it["rms_error"] for it in pid0]
    assert [it["rms_error"] for it in d] != [it["rms_error"] for it in pid]


def test_d_type_ilc_learns_the_repeating_part():
    """Arimoto's D-type ILC with a one-sample look-ahead contracts when ``|1 - L_D dt / M| < 1``
    (the stability check's ILC radius, below one for this law and not computed for the PD
    law): the feedforward learns the arm's dynamics, and the error falls trial after trial, far
    below the PD law's, which does not learn."""
    d = _session("d_ilc")
    rms = np.array([np.linalg.norm(it["rms_error"]) for it in d.iterations])
    pd = _session("pd")
    rms_pd = np.array([np.linalg.norm(it["rms_error"]) for it in pd.iterations])
    assert np.all(np.diff(rms) < 0)
    assert rms[-1] < 0.05 * rms[0]
    assert rms[-1] < 0.05 * rms_pd[-1]
    assert np.ptp(rms_pd) < 1e-3 * rms_pd[0]  # PD: the same error every trial
    assert d.stability.ilc_radius is not None and d.stability.ilc_radius < 1.0
    assert pd.stability.ilc_radius is None


LAW_MODULE = '''
"""A law defined outside the package: tau = clip(K_P e + K_D e', +-limit), limit = ki[0]."""
from rehab_ilc.numerics.jit import leaf_inline


@leaf_inline
def saturate(ctrl, dt, i, ref, meas, state, learned, out, scale, inner):
    for j in range(2):
        if out.tau[j] > ctrl.ki[0]:
            out.tau[j] = ctrl.ki[0]
        elif out.tau[j] < -ctrl.ki[0]:
            out.tau[j] = -ctrl.ki[0]
'''

SCRIPT = """
import json, sys
from rehab_ilc.control import registry
registry.register(registry.Law("saturated_pd", ("mylaw:saturate",), "PD, saturated at ki[0]"))
from rehab_ilc.io.config import load_config
from rehab_ilc.simulation.session import simulate
cfg = load_config(preset="paper", overrides=["controller.kind='saturated_pd'", "controller.ki=[0.5, 0.5]",
                                             "simulation.dt=1e-3", "simulation.iterations=1",
                                             "simulation.max_error=10.0"])
t = simulate(cfg).trials[0]
print(json.dumps({"tau": t.tau_cmd[:200].tolist(), "e": t.e_meas[:200].tolist(), "ed": t.ed_meas[:200].tolist(),
                  "kp": cfg.controller.kp, "kd": cfg.controller.kd}))
"""


@pytest.mark.slow
def test_a_law_added_in_one_place_runs_end_to_end(tmp_path):
    """A law registered from the user's own module (its step and one register call) runs in a
    session, torque by its own equation, and kernels cached before it existed (this run's
    cache) are not reused for it."""
    import json

    (tmp_path / "mylaw.py").write_text(textwrap.dedent(LAW_MODULE))
    env = dict(os.environ, PYTHONPATH=f"{tmp_path}{os.pathsep}{os.environ.get('PYTHONPATH', '')}")
    run = subprocess.run([sys.executable, "-c", SCRIPT], env=env, capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stderr[-2000:]
    got = json.loads(run.stdout.strip().splitlines()[-1])
    e, ed = np.array(got["e"]), np.array(got["ed"])
    want = np.clip(np.array(got["kp"]) * e + np.array(got["kd"]) * ed, -0.5, 0.5)
    np.testing.assert_allclose(got["tau"], want, rtol=1e-12, atol=1e-15)
    assert np.abs(got["tau"]).max() == 0.5  # it saturated: not the plain PD law

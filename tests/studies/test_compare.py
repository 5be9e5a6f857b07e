"""The rows of ``rehab-ilc ablation`` and ``rehab-ilc compare``: every figure is the one its
run's per-trial metrics give."""

from types import SimpleNamespace

import numpy as np
import pytest

from rehab_ilc.io.config import load_config
from rehab_ilc.simulation.session import simulate
from rehab_ilc.studies.compare import _row, compare


def _result(rms: np.ndarray, diverged_at=None):
    return SimpleNamespace(iterations=[{"rms_error": list(r)} for r in rms], diverged_at=diverged_at)


def test_an_ablation_row_is_what_its_trials_give():
    """60 trials whose RMS errors fall, jump once and fall again: each column of the row, in
    degrees, from those numbers."""
    k = np.arange(1, 61)
    rms = np.column_stack([0.02 / k, 0.01 / np.sqrt(k)])
    rms[54] *= 3.0  # a bad trial late on: the worst ratio to the best so far, and the worst from 50
    row = _row("faithful", "eq. 5", _result(rms, {"trial": 61, "time": 0.5, "joint": 2}))
    deg = np.degrees(rms)
    assert (row["variant"], row["what"], row["trials_completed"]) == ("faithful", "eq. 5", 60)
    assert row["diverged_at"] == {"trial": 61, "time": 0.5, "joint": 2}
    np.testing.assert_allclose(row["rms_deg_trial_5"], deg[4], atol=5e-5)
    np.testing.assert_allclose(row["rms_deg_trial_50"], deg[49], atol=5e-5)
    np.testing.assert_allclose(row["rms_deg_last"], deg[-1], atol=5e-5)
    np.testing.assert_allclose(row["best_rms_deg"], deg.min(axis=0), atol=5e-5)
    np.testing.assert_allclose(row["max_rms_deg_from_50"], deg[49:].max(axis=0), atol=5e-5)
    ratio = (rms / np.minimum.accumulate(rms, axis=0)).max()
    assert row["worst_ratio_to_best_so_far"] == pytest.approx(ratio, abs=5e-4) and 2.9 < ratio < 3.0
    assert row["iterations"] is not None and len(row["iterations"]) == 60
    # "from trial 50" includes trial 50 itself
    rms[49] *= 10.0
    row = _row("faithful", "eq. 5", _result(rms))
    np.testing.assert_allclose(row["max_rms_deg_from_50"], np.degrees(rms[49]), atol=5e-5)


def test_a_short_or_empty_run_leaves_the_trials_it_did_not_reach_empty():
    short = _row("s", "", _result(np.full((7, 2), 0.01)))
    assert short["rms_deg_trial_5"] is not None and short["rms_deg_trial_50"] is None
    assert short["max_rms_deg_from_50"] is None
    empty = _row("e", "", _result(np.zeros((0, 2))))
    assert empty["trials_completed"] == 0
    assert all(
        empty[k] is None for k in ("rms_deg_trial_5", "rms_deg_last", "best_rms_deg", "worst_ratio_to_best_so_far")
    )


def test_a_comparison_row_is_its_controllers_own_run():
    overrides = ["simulation.iterations=2"]
    rows = compare("impedance", ["pd", "combined"], overrides=overrides)
    assert [r["controller"] for r in rows] == ["pd", "combined"]
    for row in rows:
        result = simulate(
            load_config(preset="impedance", overrides=[*overrides, f"controller.kind={row['controller']}"])
        )
        it = result.iterations
        assert row["trials_completed"] == len(it) == 2 and row["iterations"] == it
        np.testing.assert_allclose(row["rms_error_deg_first"], np.degrees(it[0]["rms_error"]), atol=5e-5)
        np.testing.assert_allclose(row["rms_error_deg_last"], np.degrees(it[-1]["rms_error"]), atol=5e-5)
        np.testing.assert_allclose(row["rms_impedance_residual_first"], it[0]["rms_impedance_residual"], atol=5e-4)
        np.testing.assert_allclose(row["rms_impedance_residual_last"], it[-1]["rms_impedance_residual"], atol=5e-4)
        assert row["max_contact_force_all"] == pytest.approx(max(i["max_contact_force_norm"] for i in it), abs=5e-4)


def test_the_comparison_figure_shows_the_residual_with_a_patient(tmp_path, monkeypatch):
    """With a patient the figure plots each controller's impedance residual (what the impedance
    laws are judged by) beside its tracking error and contact force; without, the errors alone."""
    import rehab_ilc.analysis.figures as figures

    saved = []
    monkeypatch.setattr(figures, "_save", lambda fig, path: saved.append(fig) or path)
    its = [
        {
            "k": k,
            "rms_error": [0.1 / k, 0.05 / k],
            "rms_contact_force": [3.0, 4.0],
            "rms_impedance_residual": [6.0 / k, 8.0 / k],
        }
        for k in (1, 2, 3)
    ]
    figures.comparison_figure({"pd": its, "combined": its}, tmp_path / "c.png", "t")
    axes = saved[-1].axes
    assert len(axes) == 4 and axes[2].get_title().startswith("impedance residual")
    np.testing.assert_allclose(axes[2].lines[0].get_ydata(), [10.0, 5.0, 10.0 / 3])  # |(6, 8)| / k
    np.testing.assert_allclose(axes[3].lines[0].get_ydata(), [5.0, 5.0, 5.0])
    plain = [{"k": k, "rms_error": [0.1, 0.05]} for k in (1, 2)]
    figures.comparison_figure({"pd": plain}, tmp_path / "p.png", "t")
    assert len(saved[-1].axes) == 2


def _table(path):
    """A Markdown table's body rows, each a list of its cells."""
    rows = [ln.strip("|").split(" | ") for ln in path.read_text().splitlines()[2:]]
    return [[c.strip() for c in r] for r in rows]


def test_the_tables_say_what_each_run_gave_and_dash_what_it_did_not(tmp_path):
    """``ablation.md`` and ``compare.md``, written into a directory that does not exist yet (and
    again into one that does): a value a run gave is its number to 3 decimals, a pair ``a / b``;
    a value it did not reach, or a stop that did not happen, is ``-``; a stop names its trial
    and time (and joint)."""
    import json

    from rehab_ilc.studies.compare import write_ablation, write_compare

    its = [{"k": k, "rms_error": [0.01 / k, 0.02 / k]} for k in (1, 2, 3)]
    full = _row("faithful", "eq. 5", _result(np.full((60, 2), 0.01)))
    cut = _row("robust", "", _result(np.full((7, 2), 0.02), {"trial": 8, "time": 0.25, "joint": 2}))
    for r in (full, cut):
        r["iterations"] = its
    out = write_ablation([full, cut], tmp_path / "new" / "ablation")
    a, b = _table(out / "ablation.md")
    deg1, deg2 = f"{np.degrees(0.01):.3f}", f"{np.degrees(0.02):.3f}"
    assert a == ["faithful", *[f"{deg1} / {deg1}"] * 4, "1.00", "-"]
    assert b == ["robust", f"{deg2} / {deg2}", "-", f"{deg2} / {deg2}", "-", "1.00", "trial 8, t = 0.250 s, joint 2"]
    assert json.loads((out / "ablation.json").read_text())[1]["diverged_at"]["trial"] == 8
    assert (out / "ablation.png").stat().st_size > 0
    assert write_ablation([cut], out) == out and len(_table(out / "ablation.md")) == 1

    rows = [
        {"controller": "pd", "iterations": its, "diverged_at": None, "rms_error_deg_first": [1.0, 2.0],
         "rms_error_deg_last": [0.5, 0.25], "max_contact_force_all": 12.3456},
        {"controller": "combined", "iterations": its, "diverged_at": {"trial": 3, "time": 0.5},
         "rms_error_deg_first": [3.0, 4.0], "rms_error_deg_last": [0.125, 0.0625],
         "rms_contact_force_last": [1.0, 2.0], "max_contact_force_all": 40.0,
         "rms_impedance_residual_first": [6.0, 8.0], "rms_impedance_residual_last": [0.5, 0.75]},
    ]  # fmt: skip
    out = write_compare(rows, tmp_path / "other" / "new" / "compare", "t")
    pd_, comb = _table(out / "compare.md")
    assert pd_ == ["pd", "1.000 / 2.000", "0.500 / 0.250", "-", "12.346", "-", "-", "-"]
    assert comb == [
        "combined", "3.000 / 4.000", "0.125 / 0.062", "1.000 / 2.000", "40.000", "6.000 / 8.000",
        "0.500 / 0.750", "trial 3, t = 0.500 s",
    ]  # fmt: skip
    assert (out / "compare.png").stat().st_size > 0
    assert json.loads((out / "compare.json").read_text()) == rows
    assert write_compare(rows[:1], out, "t") == out and len(_table(out / "compare.md")) == 1

"""Study and tuning files: one-line errors naming the field, distributions against theory,
the members' plan, resolution of the base."""

import numpy as np
import pytest
from scipy import stats

from rehab_ilc.studies.spec import (
    StudyError,
    check_members,
    member_config,
    parse_study,
    parse_tune,
    plan_members,
    read_toml,
    resolve_base,
    sample_population,
)


def _study(**over):
    data = {
        "base": {"preset": "robust", "set": {"simulation.iterations": 3}},
        "population": {"size": 4, "seed": 7, "vary": {}},
    }
    data.update(over)
    return data


@pytest.mark.parametrize(
    "data, expect",
    [
        ({"population": {"size": 0}}, "population.size: Input should be greater than or equal to 1"),
        ({"population": {"vary": {"arm.masses": {"dist": "beta"}}}}, 'population.vary."arm.masses": dist must be'),
        ({"population": {"vary": {"arm.masses": {"low": 1}}}}, 'population.vary."arm.masses": needs dist'),
        (
            {"population": {"vary": {"arm.masses": {"dist": "uniform", "low": [1, 1], "high": [0.5, 2]}}}},
            'population.vary."arm.masses": high must be > low',
        ),
        (
            {"population": {"vary": {"arm.masses": {"dist": "uniform", "low": [1, 1], "high": [2, 2, 2]}}}},
            "same length",
        ),
        ({"population": {"vary": {"arm.masses": {"dist": "normal", "mean": 1, "std": 0}}}}, ".std"),
        ({"grid": {"controller.kp": []}}, 'grid."controller.kp": List should have at least 1 item'),
        ({"chunk": 0}, "chunk: Input should be greater than or equal to 1"),
        ({"bogus": 1}, "bogus: unknown key"),
        (
            {"grid": {"noise.seed": [1]}, "population": {"vary": {"noise.seed": {"dist": "choice", "values": [1]}}}},
            "either in grid or in population.vary",
        ),
    ],
)
def test_bad_study_files_are_one_line_naming_the_field(data, expect):
    with pytest.raises(StudyError) as err:
        parse_study(data)
    msg = str(err.value)
    assert expect in msg and "\n" not in msg


def test_unknown_config_keys_are_refused_before_any_work():
    spec = parse_study(_study(grid={"controller.forgeting": [0.0]}))
    with pytest.raises(StudyError, match=r'grid."controller.forgeting": not a config key \(controller has kind'):
        plan_members(spec.grid, spec.population)
    spec = parse_study(_study(population={"size": 2, "vary": {"arm": {"dist": "choice", "values": [1]}}}))
    with pytest.raises(StudyError, match='population.vary."arm": names a section'):
        plan_members(spec.grid, spec.population)


def test_a_member_config_out_of_range_names_the_member_and_the_field():
    spec = parse_study(_study(grid={"controller.forgetting": [0.0, 1.5]}))
    base = resolve_base(spec.base, ".")
    plan = plan_members(spec.grid, spec.population)
    with pytest.raises(StudyError) as err:
        check_members(base, plan)
    msg = str(err.value)
    assert msg.startswith("member 4 (controller.forgetting=1.5): controller.forgetting: Input should be less than 1")
    with pytest.raises(StudyError, match="fixes the shape of a batch"):
        check_members(base, plan_members({"simulation.dt": [1e-3]}, spec.population), ("simulation.dt",))
    # a grid of a pair and a number: planned as it is, and the number's member refused by name
    ragged = parse_study(_study(grid={"controller.kd": [[8.0, 8.0], 9.0]}))
    with pytest.raises(
        StudyError, match=r"^member 4 \(controller.kd=9.0\): controller.kd: Input should be a valid list"
    ):
        check_members(base, plan_members(ragged.grid, ragged.population))


def test_imu_angles_are_refused_before_any_work():
    """A study runs compiled batches; IMU angles are fused in Python at every sample."""
    over = {"imu.enabled": True, "noise.position_quantum": 0.0, "noise.velocity_std": 0.0}
    spec = parse_study({"base": {"preset": "robust", "set": over}})
    base = resolve_base(spec.base, ".")
    with pytest.raises(StudyError, match=r"^imu.enabled: .*rehab-ilc sensors$"):
        check_members(base, plan_members(spec.grid, spec.population))


def test_base_resolution_and_its_errors(tmp_path):
    (tmp_path / "arm.toml").write_text("[arm]\nmasses = [1.5, 1.1]\n")
    spec = parse_study({"base": {"preset": "robust", "config": "arm.toml", "set": {"controller.kp": [9, 9]}}})
    base = resolve_base(spec.base, tmp_path)
    assert base["arm"]["masses"] == [1.5, 1.1] and base["controller"]["kp"] == [9, 9]
    assert base["controller"]["kind"] == "ailc"  # the preset underneath
    with pytest.raises(StudyError, match="base.config: no such file"):
        resolve_base(parse_study({"base": {"config": "nope.toml"}}).base, tmp_path)
    with pytest.raises(StudyError, match=r"base: controller.kp.0: Input should be greater than 0"):
        resolve_base(parse_study({"base": {"set": {"controller.kp": [-1, 1]}}}).base, tmp_path)
    with pytest.raises(StudyError, match="base: preset: unknown preset 'nope'"):
        resolve_base(parse_study({"base": {"preset": "nope"}}).base, tmp_path)


def _draws(dist: dict, size=20000, seed=3):
    spec = parse_study({"population": {"size": size, "seed": seed, "vary": {"x.y": dist}}})
    return sample_population(spec.population)["x.y"]


def test_distributions_against_theory():
    u = _draws({"dist": "uniform", "low": [0.8, 2.0], "high": [1.2, 3.0]})
    assert u.shape == (20000, 2)
    for j, (lo, hi) in enumerate([(0.8, 1.2), (2.0, 3.0)]):
        assert stats.kstest(u[:, j], stats.uniform(lo, hi - lo).cdf).pvalue > 1e-3
    ln = _draws({"dist": "lognormal", "mean": [5.0, 4.0], "sigma": 0.3})
    # mean is the values' mean; sigma the standard deviation of their logarithm
    assert np.allclose(ln.mean(axis=0), [5.0, 4.0], rtol=0.01)
    assert np.allclose(np.log(ln).std(axis=0), 0.3, rtol=0.03)
    tn = _draws({"dist": "normal", "mean": 1.0, "std": 0.5, "low": 0.5, "high": 2.0})
    assert tn.min() >= 0.5 and tn.max() <= 2.0
    ref = stats.truncnorm((0.5 - 1.0) / 0.5, (2.0 - 1.0) / 0.5, loc=1.0, scale=0.5)
    assert stats.kstest(tn, ref.cdf).pvalue > 1e-3
    ints = _draws({"dist": "integers", "low": 2, "high": 4})
    assert set(np.unique(ints)) == {2, 3, 4}
    ch = _draws({"dist": "choice", "values": [[1, 2], [3, 4]]}, size=2000)
    assert {tuple(v) for v in ch.tolist()} == {(1, 2), (3, 4)}


def test_each_key_has_its_own_stream():
    """Adding a varied key leaves the others' draws as they were."""
    one = {"arm.masses": {"dist": "uniform", "low": [0.8, 0.8], "high": [1.2, 1.2]}}
    two = {**one, "noise.seed": {"dist": "integers", "low": 0, "high": 100}}
    a = sample_population(parse_study({"population": {"size": 50, "seed": 1, "vary": one}}).population)
    b = sample_population(parse_study({"population": {"size": 50, "seed": 1, "vary": two}}).population)
    assert np.array_equal(a["arm.masses"], b["arm.masses"])
    c = sample_population(parse_study({"population": {"size": 50, "seed": 2, "vary": one}}).population)
    assert not np.array_equal(a["arm.masses"], c["arm.masses"])


def test_members_are_grid_x_population_x_seeds_seed_fastest():
    spec = parse_study(
        _study(
            population={"size": 3, "seed": 1, "vary": {"arm.masses": {"dist": "uniform", "low": 0.8, "high": 1.2}}},
            grid={"controller.forgetting": [0.0, 0.002], "controller.kp": [[8, 8], [9, 9]]},
            seeds=[5, 6],
        )
    )
    base = resolve_base(spec.base, ".")
    plan = plan_members(spec.grid, spec.population, spec.seeds, base=base)
    assert plan.size == 4 * 3 * 2
    assert plan.values["arm.masses"].shape == (24, 2)  # scalar bounds: each entry drawn
    assert plan.values["noise.seed"].tolist()[:4] == [5, 6, 5, 6]
    assert plan.replicate.tolist()[:6] == [0, 0, 1, 1, 2, 2]
    assert plan.grid_point.tolist()[::6] == [0, 1, 2, 3]
    # the grid's product, first key slowest
    assert [plan.overrides(i)["controller.forgetting"] for i in (0, 6, 12, 18)] == [0.0, 0.0, 0.002, 0.002]
    assert [plan.overrides(i)["controller.kp"] for i in (0, 6)] == [[8, 8], [9, 9]]
    # the same population member has the same arm at every grid point and seed
    masses = plan.values["arm.masses"]
    assert np.array_equal(masses[0], masses[6]) and np.array_equal(masses[0], masses[1])
    cfg = member_config(base, plan.overrides(7))
    assert cfg.noise.seed == 6 and cfg.controller.kp == [9, 9] and cfg.arm.masses == list(masses[7])


def test_tune_files():
    ok = {
        "base": {"preset": "robust"},
        "search": {"controller.kp": {"low": [2, 2], "high": [60, 60], "log": True}},
    }
    spec = parse_tune(ok)
    assert spec.objective.statistic == "p90" and spec.budget.trials == 60 and spec.validate_.seed == 99
    assert parse_tune({**ok, "budget": {"trials": 100_000}}).budget.trials == 100_000
    for bad, expect in [
        ({"search": {}}, "search: Dictionary should have at least 1 item"),
        ({"search": {"arm.masses": {"low": 1, "high": 2}}}, "searches the controller's keys only"),
        ({"search": {"controller.kp": {"low": 2}}}, 'search."controller.kp": needs low and high'),
        ({"search": {"controller.kp": {"low": 0, "high": 2, "log": True}}}, "log = true needs low > 0"),
        ({**ok, "objective": {"statistic": "p99"}}, "objective.statistic: Input should be 'p50', 'p90', 'mean'"),
        ({**ok, "validate": {"size": 0}}, "validate.size: Input should be greater than or equal to 1"),
        ({**ok, "budget": {"trials": 100_001}}, "budget.trials: Input should be less than or equal to 100000"),
    ]:
        with pytest.raises(StudyError) as err:
            parse_tune({**ok, **bad})
        assert expect in str(err.value), str(err.value)


def test_member_config_leaves_the_base_as_it_was():
    import copy

    base = resolve_base(parse_study(_study()).base, ".")
    before = copy.deepcopy(base)
    cfg = member_config(base, {"arm.masses": [1.5, 1.1], "controller.kp": [9, 9], "arm.lengths": [0.4, 0.4]})
    assert base == before
    assert cfg.arm.masses == [1.5, 1.1] and cfg.arm.lengths == [0.4, 0.4] and cfg.controller.kp == [9, 9]
    assert cfg.arm.com == base["arm"]["com"] and cfg.controller.kd == base["controller"]["kd"]


@pytest.mark.parametrize("what", ["STUDY", "TUNE", "base.config"])
@pytest.mark.parametrize(
    "text, expect",
    [
        (
            '[grid]\n"controller.kp" = ' + "[" * 5000 + "]" * 5000,
            r'line 2 \(grid\."controller\.kp"\): arrays and tables',
        ),
        ("[population]\nsize = " + "9" * 4400, r"line 2 \(population\.size\): integers may have at most 4300"),
    ],
    ids=["nested 5000 deep", "4400 digits"],
)
def test_a_file_python_cannot_read_is_one_line_naming_the_file_and_the_key(tmp_path, what, text, expect):
    f = tmp_path / "s.toml"
    f.write_text(text + "\n")
    with pytest.raises(StudyError, match=rf"^{what}: {f}: {expect}") as err:
        read_toml(f, what)
    assert "\n" not in str(err.value)


def test_a_base_config_python_cannot_read_names_it(tmp_path):
    (tmp_path / "deep.toml").write_text("[controller]\nkp = " + "[" * 5000 + "]" * 5000 + "\n")
    spec = parse_study({"base": {"config": "deep.toml"}})
    with pytest.raises(StudyError, match=r"^base: base\.config: .*deep\.toml: line 2 \(controller\.kp\)"):
        resolve_base(spec.base, tmp_path)


def test_a_long_value_in_a_study_error_is_cut():
    with pytest.raises(StudyError) as err:
        parse_study(_study(seeds=[-1] * 5000))
    msg = str(err.value)
    assert len(msg) < 600 and msg.endswith("; and 4995 more"), msg[:600]


def test_a_population_beyond_the_memory_budget_is_refused_before_it_is_drawn():
    import time
    import tracemalloc

    spec = parse_study(_study(population={"size": 10_000_000, "vary": {"arm.masses": _U}}, grid={"noise.seed": [1, 2]}))
    tracemalloc.start()
    t0 = time.perf_counter()
    with pytest.raises(StudyError) as err:
        plan_members(spec.grid, spec.population, base={"simulation": {"iterations": 20}})
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    msg = str(err.value)
    assert msg.startswith("population.size: 20000000 members (2 grid points x population.size = 10000000 x 1 seeds)")
    assert "population.max_memory" in msg and "\n" not in msg, msg
    assert time.perf_counter() - t0 < 5 and peak < 10_000_000  # nothing of the population was allocated


def test_the_budget_is_population_max_memory_when_set():
    from rehab_ilc.studies.spec import members_memory

    need = members_memory(100, 3, 1)
    fits = parse_study(_study(population={"size": 100, "vary": {"arm.masses": _U}, "max_memory": need}))
    assert plan_members({}, fits.population, base={"simulation": {"iterations": 3}}).size == 100
    over = parse_study(_study(population={"size": 101, "vary": {"arm.masses": _U}, "max_memory": need}))
    with pytest.raises(StudyError, match=r"budget of .* \(population\.max_memory\): at most 100 members fit"):
        plan_members({}, over.population, base={"simulation": {"iterations": 3}})


def test_a_held_out_population_beyond_the_budget_is_refused_before_the_tuning_starts():
    from rehab_ilc.studies.tune import prepare_tune

    spec = parse_tune(
        {
            "base": {"preset": "robust", "set": {"simulation.iterations": 3}},
            "population": {"size": 2, "max_memory": 10**6},
            "validate": {"size": 10_000},
            "search": {"controller.kp": {"low": 1, "high": 2}},
        }
    )
    with pytest.raises(StudyError, match=r"^population\.size: 10000 members .*population\.max_memory"):
        prepare_tune(spec)


def test_the_memory_estimate_covers_the_plan_and_its_trials_metrics():
    """:func:`members_memory` is an estimate from above: of 3000 members with 2 varied keys and
    200 trials, it covers the plan measured (tracemalloc) plus every trial's metrics as a
    session gives them, in float64; more members, keys or trials never need less. The count
    :func:`check_members_memory` returns is the plan's."""
    import tracemalloc

    from rehab_ilc.io.config import load_config
    from rehab_ilc.simulation.session import simulate
    from rehab_ilc.studies.spec import check_members_memory, members_memory

    its = simulate(load_config(preset="robust", overrides=["simulation.iterations=1"])).iterations
    values = sum(len(v) if isinstance(v, (list, tuple)) else 1 for n, v in its[0].items() if n != "k")
    n, trials = 3000, 200
    spec = parse_study(_study(population={"size": n, "seed": 1, "vary": {"arm.masses": _U, "arm.lengths": _U}}))
    tracemalloc.start()
    plan = plan_members({}, spec.population, base={"simulation": {"iterations": trials}})
    planned = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert plan.size == n
    assert members_memory(n, trials, 2) >= planned + n * trials * values * 8, (planned, values)
    base = members_memory(10, 5, 1)
    assert min(members_memory(11, 5, 1), members_memory(10, 6, 1), members_memory(10, 5, 2)) > base
    grid = {"controller.kp": [1.0, 2.0, 3.0]}
    assert check_members_memory(grid, spec.population, [4, 5], trials) == 3 * n * 2


def test_checking_members_tells_its_progress():
    spec = parse_study(_study(population={"size": 2500, "seed": 1, "vary": {"arm.masses": _U}}))
    base = resolve_base(spec.base, ".")
    plan = plan_members({}, spec.population, base=base)
    calls = []
    check_members(base, plan, progress=lambda done, total: calls.append((done, total)))
    assert calls == [(1000, 2500), (2000, 2500), (2500, 2500)]


_U = {"dist": "uniform", "low": [0.8, 0.8], "high": [1.2, 1.2]}

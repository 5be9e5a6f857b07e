"""Benchmarks, in one run, side by side on one scenario: the paper's arm, a 1 s trial at a
1 ms control period with RK4 (``rehab-ilc bench [--json]``; method and results in
``benchmarks/README.md``). Timings are medians of repeated runs on this machine; the figures
that matter are the ratios, which a second process or a slower machine shifts much less.

Needs the bench extras (``pip install ".[bench]"``: MuJoCo and python-control).
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import tempfile
import time

import numpy as np

TARGETS = {  # what the benchmark is held to (the report says met or not met)
    "rollout_ratio": 25.0,  # trial at least 25x faster than mujoco.rollout without a controller
    "python_control_ratio": 1000.0,  # and 1000x faster than python-control
    "batch_steps_per_s": 10e6,
    "batch_end_to_end_share": 0.9,  # end to end at least 0.9x the kernel's throughput
    "warm_start_s": 3.0,
    "cold_start_s": 20.0,
}
KP, KD = 8.0, 8.0  # the PD law of the MuJoCo and python-control loops (the paper's gains)


def _median_time(fn, repeat: int, warmup: int = 2, rounds: int = 5) -> float:
    """The best over ``rounds`` of the median of ``repeat`` timed calls (s): the median rejects
    outliers within a round, the best of rounds a round disturbed by the rest of the machine.
    Every contender is timed the same way."""
    for _ in range(warmup):
        fn()
    best = math.inf
    for _ in range(rounds):
        ts = []
        for _ in range(max(1, repeat // rounds)):
            t = time.perf_counter()
            fn()
            ts.append(time.perf_counter() - t)
        best = min(best, float(np.median(ts)))
    return best


def _scenario():
    from .io.config import load_config

    # the robust preset: the full adaptive law (sat, projection, forgetting) at 1 ms, with noise
    return load_config(preset="robust", overrides=["simulation.iterations=1"])


def bench_trial(repeat: int = 200) -> dict:
    """One compiled trial (kernel only) and one trial of a session (with metrics and learning).

    Parameters
    ----------
    repeat : int, optional
        Timed calls of the compiled trial, spread over the rounds of the median timing.

    Returns
    -------
    dict
        ``trial_ms`` (the compiled trial, ms), ``session_trial_ms`` (a 20-trial session of the
        robust preset per trial, ms) and ``steps`` (control steps in one trial).
    """
    from .simulation.kernel import ExerciseSignals, Learned, Stepping, TrialNoise, run_trial
    from .simulation.member import Member
    from .simulation.result import TrialLog
    from .simulation.session import simulate

    cfg = _scenario()
    mem = Member(cfg)
    plant, nq, nqd, td, nf = mem.trial_inputs(1)
    log = TrialLog.empty(mem.n, mem.m, mem.u_ff, 1.0, 1)
    args = (
        plant,
        mem.sensors,
        mem.ctrl,
        Stepping(mem.dt, 1, cfg.simulation.max_error),
        mem.x0,
        ExerciseSignals(mem.q_des, mem.qd_des, mem.f_des, td, mem.tau_vol),
        TrialNoise(nq, nqd, nf),
        Learned(mem.u_ff, mem.theta_prev),
        log.buffers(),
    )
    trial = _median_time(lambda: run_trial(*args), repeat)
    from .io.config import load_config

    cfg20 = load_config(preset="robust", overrides=["simulation.iterations=20", "simulation.keep_trials='none'"])
    session = _median_time(lambda: simulate(cfg20), 5, warmup=1, rounds=5) / 20
    return {"trial_ms": trial * 1e3, "session_trial_ms": session * 1e3, "steps": mem.n - 1}


def bench_mujoco(repeat: int = 200) -> dict:
    """MuJoCo on the same arm (RK4, 1 ms): ``mujoco.rollout`` open loop, and a PD loop from Python.

    Parameters
    ----------
    repeat : int, optional
        Timed rollouts, spread over the rounds of the median timing; the PD loop is timed
        ``max(10, repeat // 10)`` times.

    Returns
    -------
    dict
        ``mujoco_rollout_ms`` and ``mujoco_pd_ms`` (one 1 s trial each, ms), and ``mujoco`` (its
        version).
    """
    import mujoco
    from mujoco import rollout

    from .testing.oracles import mujoco_model
    from .trajectories import paper_sinusoid, time_grid

    cfg = _scenario()
    arm = cfg.arm_model()
    model, data = mujoco_model(arm, timestep=1e-3, integrator="RK4", actuated=True)
    traj = paper_sinusoid(time_grid(1.0, 1e-3))
    nstep = traj.n_samples - 1
    data.qpos[:] = traj.q[0]
    data.qvel[:] = traj.qd[0]
    mujoco.mj_forward(model, data)
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    state0 = np.empty(mujoco.mj_stateSize(model, spec))
    mujoco.mj_getState(model, data, state0, spec)
    ctrl0 = np.zeros((1, nstep, model.nu))
    out_state = np.empty((1, nstep, state0.size))
    out_sens = np.empty((1, nstep, 0))

    def roll():
        rollout.rollout(
            [model], [data], state0[None], ctrl0, nstep=nstep, state=out_state, sensordata=out_sens, skip_checks=True
        )

    rollout_s = _median_time(roll, repeat)

    qd_des, vd_des = traj.q, traj.qd

    def pd_loop():
        mujoco.mj_setState(model, data, state0, spec)
        for i in range(nstep):
            data.ctrl[:] = KP * (qd_des[i] - data.qpos) + KD * (vd_des[i] - data.qvel)
            mujoco.mj_step(model, data)

    pd_s = _median_time(pd_loop, max(10, repeat // 10))
    return {"mujoco_rollout_ms": rollout_s * 1e3, "mujoco_pd_ms": pd_s * 1e3, "mujoco": mujoco.__version__}


def bench_python_control(repeat: int = 3) -> dict:
    """The same PD closed loop as a python-control ``nlsys``, ``input_output_response`` with max_step 1 ms.

    Parameters
    ----------
    repeat : int, optional
        Timed runs, one per round (the best is kept).

    Returns
    -------
    dict
        ``python_control_ms`` (one 1 s trial, ms) and ``python_control`` (its version).
    """
    import control as ct

    from .trajectories import paper_sinusoid, time_grid

    cfg = _scenario()
    arm = cfg.arm_model()
    w = 2 * math.pi

    def update(t, x, u, params):
        q, qd = x[:2], x[2:]
        q_des = np.array([math.sin(w * t), math.cos(w * t)])
        v_des = np.array([w * math.cos(w * t), -w * math.sin(w * t)])
        tau = KP * (q_des - q) + KD * (v_des - qd)
        return np.concatenate([qd, arm.forward_dynamics(q, qd, tau)])

    sys_cl = ct.nlsys(update, None, inputs=0, outputs=4, states=4, name="arm_pd")
    t = time_grid(1.0, 1e-3)
    traj = paper_sinusoid(t)
    x0 = np.concatenate([traj.q[0], traj.qd[0]])

    def run():
        ct.input_output_response(sys_cl, t, 0, x0, solve_ivp_kwargs={"max_step": 1e-3})

    return {
        "python_control_ms": _median_time(run, repeat, warmup=1, rounds=repeat) * 1e3,
        "python_control": ct.__version__,
    }


def bench_batch(members: int = 1000, trials: int = 5) -> dict:
    """``simulate_batch`` of ``members`` sessions of the robust preset that differ in their
    noise seed and arm masses: given as one config and the values that vary (``vary=``, the
    ``batch_*`` figures), and as one config per member (``batch_configs_*``).

    Parameters
    ----------
    members : int, optional
        Sessions in the batch.
    trials : int, optional
        Trials per session (``simulation.iterations``).

    Returns
    -------
    dict
        Throughputs in control steps per second end to end and in the kernel alone, for both
        forms and for the kernel on one thread, the Python time per member (us), the thread
        scaling, and ``batch_members``, ``batch_trials``, ``batch_seconds`` and ``threads``.
    """
    from .io.config import load_config
    from .simulation import batch as batch_mod

    base = load_config(preset="robust", overrides=[f"simulation.iterations={trials}"])

    def vary(n):
        return {"noise.seed": list(range(n)), "arm.masses": [[1.0 + 0.2 * (s % 7) / 7, 1.0] for s in range(n)]}

    batch_mod.simulate_batch(base, vary=vary(4))  # compile
    varied = vary(members)
    cfgs = [
        base.replace(**{key: values[i] for key, values in varied.items()}) for i in range(members)
    ]  # the same members, validated one by one (not timed)
    kernel_time = [0.0]
    # timed where the batch looks the kernel up (its module's own name for it)
    originals = {name: getattr(batch_mod, name) for name in ("run_sessions",)}

    def timing(fn):
        def timed(*a):
            t0 = time.perf_counter()
            fn(*a)
            kernel_time[0] += time.perf_counter() - t0

        return timed

    for name, fn in originals.items():
        setattr(batch_mod, name, timing(fn))

    import numba

    threads = numba.get_num_threads()

    def best_of_three(run):
        best, best_kernel = math.inf, math.inf
        for _ in range(3):  # the best of three rounds, each with its own setup (simulate_batch makes one)
            kernel_time[0] = 0.0
            t0 = time.perf_counter()
            result = run()
            if time.perf_counter() - t0 < best:
                best, best_kernel = time.perf_counter() - t0, kernel_time[0]
        return result, best, best_kernel

    def by_vary():
        return batch_mod.simulate_batch(base, vary=varied)

    try:
        result, total, kernel = best_of_three(by_vary)
        listed, total_list, kernel_list = best_of_three(lambda: batch_mod.simulate_batch(cfgs))
        # the same kernel on one thread: what a member-trial costs one core, and what the
        # second thread adds (a virtual CPU need not be a whole core)
        numba.set_num_threads(1)
        _, _, kernel_1 = best_of_three(by_vary)
    finally:
        numba.set_num_threads(threads)
        for name, fn in originals.items():
            setattr(batch_mod, name, fn)
    assert listed.control_steps == result.control_steps
    member_trials = members * trials
    return {
        "batch_steps_per_s": result.control_steps / total,
        "batch_kernel_steps_per_s": result.control_steps / kernel,
        "batch_end_to_end_share": kernel / total,
        "batch_python_us_per_member": (total - kernel) / members * 1e6,
        "batch_configs_steps_per_s": listed.control_steps / total_list,
        "batch_configs_kernel_steps_per_s": listed.control_steps / kernel_list,
        "batch_configs_python_us_per_member": (total_list - kernel_list) / members * 1e6,
        "batch_kernel_1_thread_steps_per_s": result.control_steps / kernel_1,
        "batch_kernel_us_per_member_trial_1_thread": kernel_1 / member_trials * 1e6,
        "batch_thread_scaling": kernel_1 / kernel,
        "batch_members": members,
        "batch_trials": trials,
        "batch_seconds": total,
        "threads": threads,
    }


def bench_start() -> dict:
    """``rehab-ilc simulate --preset paper`` end to end in a fresh process: JIT cache empty, then warm.

    Returns
    -------
    dict
        ``cold_start_s`` (the first run, empty cache, s) and ``warm_start_s`` (the median of two
        runs after it, s).
    """
    exe = [sys.executable, "-m", "rehab_ilc.cli", "simulate", "--preset", "paper", "--quiet"]
    with tempfile.TemporaryDirectory() as cache, tempfile.TemporaryDirectory() as out:
        env = dict(os.environ, NUMBA_CACHE_DIR=cache)
        times = []
        for _ in range(3):  # cold, then warm twice (the median of the warm runs is reported)
            t0 = time.perf_counter()
            subprocess.run(exe + ["--out", out, "--overwrite"], env=env, check=True, capture_output=True)
            times.append(time.perf_counter() - t0)
    return {"cold_start_s": times[0], "warm_start_s": float(np.median(times[1:]))}


def run_all(quick: bool = False) -> dict:
    """Every benchmark of this module, and the ratios the targets (:data:`TARGETS`) are on.

    Parameters
    ----------
    quick : bool, optional
        Fewer repetitions and a batch of 100 members instead of 1000 (a quick look, less
        precise).

    Returns
    -------
    dict
        The results of each ``bench_*`` function, plus ``rollout_ratio``, ``mujoco_pd_ratio`` and
        ``python_control_ratio`` (how many times faster the compiled trial is), ``date`` and
        ``machine``.
    """
    res = {}
    res.update(bench_trial(50 if quick else 200))
    res.update(bench_mujoco(50 if quick else 200))
    res.update(bench_python_control(1 if quick else 3))
    res.update(bench_batch(100 if quick else 1000))
    res.update(bench_start())
    res["rollout_ratio"] = res["mujoco_rollout_ms"] / res["trial_ms"]
    res["mujoco_pd_ratio"] = res["mujoco_pd_ms"] / res["trial_ms"]
    res["python_control_ratio"] = res["python_control_ms"] / res["trial_ms"]
    res["date"] = time.strftime("%Y-%m-%d")
    res["machine"] = f"{os.cpu_count()} cores, {platform_name()}"
    return res


def platform_name() -> str:
    """The processor and the Python version, for the report.

    Returns
    -------
    str
        ``"<processor or machine>, Python <version>"``.
    """
    import platform

    return f"{platform.processor() or platform.machine()}, Python {platform.python_version()}"


def report(res: dict) -> str:
    """The results as a text table, each against its target.

    Parameters
    ----------
    res : dict
        The results of :func:`run_all`.

    Returns
    -------
    str
        The report, one line per benchmark.
    """
    lines = [
        f"scenario: paper arm, 1 s trial, 1 ms control period, RK4 ({res['steps']} steps); {res['machine']}",
        f"  rehab_ilc trial (full adaptive ILC, compiled)   {res['trial_ms']:9.3f} ms",
        f"  rehab_ilc trial inside a session (+ learning)   {res['session_trial_ms']:9.3f} ms",
        f"  MuJoCo rollout, no controller                   {res['mujoco_rollout_ms']:9.3f} ms  "
        f"-> trial is {res['rollout_ratio']:.1f}x faster (target >= {TARGETS['rollout_ratio']:.0f}x)",
        f"  MuJoCo stepped from Python with a PD law        {res['mujoco_pd_ms']:9.3f} ms  "
        f"-> {res['mujoco_pd_ratio']:.1f}x",
        f"  python-control nlsys + input_output_response    {res['python_control_ms']:9.1f} ms  "
        f"-> {res['python_control_ratio']:.0f}x (target >= {TARGETS['python_control_ratio']:.0f}x)",
        f"  batch, {res['batch_members']} sessions x {res['batch_trials']} trials, {res['threads']} threads, "
        f"one config and vary=: {res['batch_steps_per_s'] / 1e6:.2f} M steps/s end to end, "
        f"{res['batch_kernel_steps_per_s'] / 1e6:.2f} M in the "
        f"kernel, {res['batch_end_to_end_share']:.2f}x (targets >= {TARGETS['batch_steps_per_s'] / 1e6:.0f} M "
        f"and >= {TARGETS['batch_end_to_end_share']:.1f}x; Python {res['batch_python_us_per_member']:.0f} us "
        f"a member); a config per member {res['batch_configs_steps_per_s'] / 1e6:.2f} M end to end "
        f"(Python {res['batch_configs_python_us_per_member']:.0f} us a member); on one thread "
        f"{res['batch_kernel_1_thread_steps_per_s'] / 1e6:.2f} M "
        f"({res['batch_kernel_us_per_member_trial_1_thread']:.0f} us "
        f"per member-trial), {res['threads']} threads {res['batch_thread_scaling']:.2f}x that",
        f"  rehab-ilc simulate --preset paper: cold {res['cold_start_s']:.2f} s "
        f"(target < {TARGETS['cold_start_s']:.0f}), "
        f"warm {res['warm_start_s']:.2f} s (target < {TARGETS['warm_start_s']:.0f})",
    ]
    return "\n".join(lines)


def main(as_json: bool = False, quick: bool = False) -> dict:
    """Run every benchmark (:func:`run_all`) and print the results.

    Parameters
    ----------
    as_json : bool, optional
        Print the results as JSON (the headline figures first) instead of the text report.
    quick : bool, optional
        Fewer repetitions (:func:`run_all`).

    Returns
    -------
    dict
        The results of :func:`run_all`.
    """
    res = run_all(quick)
    if as_json:
        keys = (
            "trial_ms",
            "mujoco_rollout_ms",
            "mujoco_pd_ms",
            "python_control_ms",
            "batch_steps_per_s",
            "cold_start_s",
            "warm_start_s",
        )
        print(json.dumps({**{k: res[k] for k in keys}, **{k: v for k, v in res.items() if k not in keys}}, indent=2))
    else:
        print(report(res))
    return res

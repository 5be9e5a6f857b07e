"""The real-time loop against the UDP rig, timed: not a test.

    python benchmarks/realtime.py [--seconds 60] [--json]
    python benchmarks/realtime.py --offline [--preset P] [--trials N]   # the loop without a clock, next to simulate
    python benchmarks/realtime.py --set realtime.spin=0.001  # any config override, repeatable

1. Starts ``rehab-ilc rig serve --preset impedance`` in its own process (on CPU 0 when the
   machine has two), then
2. the anchor: the loop's own deadline scheduler (the same sleep-then-spin wait) with no work
   at all for ``--baseline`` s, while the rig runs: what this machine gives any 1 kHz loop
   (and, after the session, :func:`lean_cycle` for as long: the least a cycle can do);
3. ``rehab-ilc rig run --preset impedance`` for ``--seconds`` s of trials (1 s trial, 1 s
   rest), in this process on the other CPU, and reports cycle compute time (from the read
   that brought the cycle's sample: read -> supervisor -> law -> write; the wait for a rig
   sample that came late is reported apart) p50/p99/max in microseconds, period jitter (how late each
   cycle started), missed deadlines (a command out after the next deadline) and the link
   (sensor packets the rig numbered vs received; commands sent vs accepted by the rig).

The supervisor's staleness, force and velocity limits and the rig's watchdog are relaxed here
(200 cycles, 100 N, 40 rad/s, 0.2 s) so that a pause of the machine (tens of milliseconds
happen on this machine's kind) does not end the measurement; pauses over 20 ms, which would
have tripped the default watchdog, are counted from the cycle log.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
import threading
import time

import numpy as np

from rehab_ilc.realtime.clock import empty_loop


def offline(trials: int = 6, preset: str = "impedance", overrides=(), pauses=None) -> dict:
    """The same loop against a SimulatedDevice with a continuous plant (no reset between trials:
    rests, holds and run-ups as over the rig) and no clock, next to ``simulate``: what the loop
    does to convergence when nothing pauses. RMS impedance residual of joint 1 per trial (N m).

    ``pauses`` = (rate_hz, gap_min, gap_max, until_trial): the controller pauses as this machine
    pauses it (PausingDevice, a random schedule, seed 0) through the device time of the first
    ``until_trial`` trials; then also the per-trial residual of both joints with and without
    the pauses, and the trial samples the pauses skipped in each trial."""
    from rehab_ilc.io.config import load_config
    from rehab_ilc.realtime.device import PausingDevice, SimulatedDevice, random_pauses
    from rehab_ilc.realtime.loop import RealtimeSession
    from rehab_ilc.simulation.session import simulate

    base = [f"simulation.iterations={trials}", "realtime.home_time=0.5"]
    cfg = load_config(preset=preset, overrides=[*base, *overrides])
    loop = RealtimeSession(cfg, SimulatedDevice(cfg, reset_each_trial=False), realtime=False).run()
    alone = simulate(cfg)
    res = lambda r: [round(it["rms_impedance_residual"][0], 2) for it in r.iterations]
    out = {
        "preset": preset,
        "loop_continuous_plant": res(loop),
        "simulate": res(alone),
        "loop_stop": loop.realtime["stop_reason"],
        "loop_events": [e for e in loop.events if e["event"] == "protective_stop"],
    }
    if pauses:
        rate, lo, hi, until = pauses
        rt = cfg.realtime
        seconds = rt.home_time + rt.rest + until * (cfg.trajectory.duration + rt.rest)
        # a pause skips up to gap_max samples: the supervisor's skip and staleness limits above it
        pcfg = load_config(
            preset=preset, overrides=[*base, "safety.max_skipped_samples=300", "safety.stale_cycles=300", *overrides]
        )
        dev = PausingDevice(pcfg, random_pauses(rate, lo, hi, seconds, cfg.simulation.dt))
        paused = RealtimeSession(pcfg, dev, realtime=False).run()
        both = lambda r: [[round(v, 2) for v in it["rms_impedance_residual"]] for it in r.iterations]
        out.update(
            {
                "pauses": {"rate_hz": rate, "gap": [lo, hi], "until_trial": until},
                "paused_per_trial": both(paused),
                "unpaused_per_trial": both(loop),
                "skipped_per_trial": [dev.skipped_in_trial.get(k, 0) for k in range(1, trials + 1)],
                "paused_stop": paused.realtime["stop_reason"],
            }
        )
    return out


def by_skipped(iterations, skipped, reference) -> dict:
    """The trials from the sixth on grouped by how many of their samples the rig took while
    the controller was paused (the realtime report's ``skipped_samples_per_trial``: 0, 1-20,
    21-60, over 60), each group's median RMS impedance residual per joint against the same
    trials of ``reference`` (the simulation): what learning over the link does, apart from
    what a pause does to the trial it hits."""
    by_k = {it["k"]: it["rms_impedance_residual"] for it in reference}
    med = lambda rows: np.median(rows, axis=0).round(2).tolist() if rows else None
    out = {}
    for name, lo, hi in (("0", 0, 0), ("1-20", 1, 20), ("21-60", 21, 60), (">60", 61, 10**9)):
        ks = [it["k"] for it, s in zip(iterations, skipped, strict=False) if it["k"] >= 6 and lo <= s <= hi]
        out[name] = {
            "trials": ks,
            "link": med([it["rms_impedance_residual"] for it in iterations if it["k"] in ks]),
            "simulation": med([by_k[k] for k in ks if k in by_k]),
        }
    return out


def lean_cycle(device, session, seconds: float) -> dict:
    """The second anchor: the least a Python cycle against the rig can do, at the same deadlines,
    against the same rig: drain the socket, check each datagram's header and tag (the session
    key's HMAC), copy the measurement into the law's slots, one call of the compiled law (the
    session's own, through its context), and send a tagged command packet (vent) -- no
    Measurement or Command objects, no supervisor, no recording. Its compute time is the floor
    the real cycle sits on, on this machine."""
    from rehab_ilc.core.cycle import W_FM, W_QDM, W_QM
    from rehab_ilc.realtime import packets as P
    from rehab_ilc.realtime._kernels import controller_period
    from rehab_ilc.realtime.clock import wait_until

    device.open()
    # open() connected the socket to the rig's session port (the handshake port drops commands)
    sock = device.sock
    mem, work, cfg = session.mem, session.work, session.cfg
    theta = np.zeros((mem.n, mem.m))
    dt, spin = cfg.simulation.dt, cfg.realtime.spin
    n = max(1, int(seconds / dt))
    comp = np.empty(n)
    missed = 0
    key, sid = device.key, device.session
    t0 = time.perf_counter() + dt
    for c in range(n):
        deadline = t0 + c * dt
        start = wait_until(deadline, spin)
        for data, _ in P.datagrams(sock):
            h, _ = P.header(data)
            if h is not None and h.kind == P.SENSOR and P.authentic(data, key, h.length):
                v = np.frombuffer(data, np.float64, 10, P.HEADER_SIZE)
                work[W_QM : W_QM + 2], work[W_QDM : W_QDM + 2], work[W_FM : W_FM + 2] = v[0:2], v[2:4], v[8:10]
        controller_period(session.ctx, c % mem.n, mem.u_ff, mem.theta_prev, theta)
        sock.send(P.encode_command(key, sid, device.seq, start, P.M_VENT, 0, 0, (0.0, 0.0, 0.0, 0.0)))
        device.seq += 1
        end = time.perf_counter()
        comp[c] = end - start
        missed += end > deadline + dt
    device.close()
    comp *= 1e6
    return {
        "cycles": n,
        "compute_p50_us": float(np.percentile(comp, 50)),
        "compute_p99_us": float(np.percentile(comp, 99)),
        "compute_max_us": float(comp.max()),
        "missed": int(missed),
        "missed_fraction": missed / n,
    }


def serve_rig(python, preset: str, overrides=()):
    """``rig serve --preset PRESET`` on a free port (with ``python``, the interpreter and its
    first arguments, and ``overrides``, each a ``--set``), pinned to CPU 0 when the machine has
    two, this process then on CPU 1; returns ``(process, port)`` once it serves."""
    two = (os.cpu_count() or 1) >= 2
    cmd = [*python, "rig", "serve", "--preset", preset, "--port", "0", "--set", "realtime.watchdog=0.2"]
    for o in overrides:
        cmd += ["--set", o]
    proc = subprocess.Popen((["taskset", "-c", "0"] if two else []) + cmd, stderr=subprocess.PIPE, text=True)
    lines, ready = [], threading.Event()

    def pump():
        for line in proc.stderr:
            lines.append(line.rstrip())
            if "serving:" in line:
                ready.set()

    threading.Thread(target=pump, daemon=True).start()
    if not ready.wait(120):
        proc.kill()
        raise SystemExit("the rig did not start:\n" + "\n".join(lines))
    if two:
        os.sched_setaffinity(0, {1})
    return proc, int(re.search(r"127\.0\.0\.1:(\d+)", next(x for x in lines if "serving:" in x)).group(1))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--baseline", type=float, default=10.0)
    ap.add_argument("--json", action="store_true")
    ap.add_argument(
        "--offline", action="store_true", help="only the loop against a continuous SimulatedDevice, no clock"
    )
    ap.add_argument("--trials", type=int, default=6, help="trials of --offline")
    ap.add_argument(
        "--pauses",
        type=float,
        nargs=4,
        metavar=("RATE_HZ", "GAP_MIN", "GAP_MAX", "UNTIL_TRIAL"),
        help="--offline: the controller also pauses (RATE_HZ per s, GAP_MIN..GAP_MAX periods each) "
        "through the first UNTIL_TRIAL trials",
    )
    ap.add_argument("--preset", default="impedance", help="the preset of the rig and the session (or of --offline)")
    ap.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="a config override for the session (repeatable), e.g. realtime.spin=0.001",
    )
    args = ap.parse_args(argv)
    if args.offline:
        pauses = None if args.pauses is None else (args.pauses[0], *(int(v) for v in args.pauses[1:]))
        print(
            json.dumps(
                offline(trials=args.trials, preset=args.preset, overrides=args.overrides, pauses=pauses), indent=2
            )
        )
        return

    from rehab_ilc.io.config import load_config
    from rehab_ilc.realtime.device import UdpDevice
    from rehab_ilc.realtime.loop import RealtimeSession
    from rehab_ilc.realtime.recording import load_cycles
    from rehab_ilc.simulation.session import simulate

    rig, port = serve_rig([sys.executable, "-m", "rehab_ilc.cli"], args.preset)
    try:
        cfg = load_config(
            preset=args.preset,
            overrides=[
                f"simulation.iterations={max(1, int(args.seconds // 2))}",
                "safety.stale_cycles=200",
                "safety.max_skipped_samples=200",
                "safety.max_contact_force=100",
                "safety.max_velocity=40",
                *args.overrides,
            ],
        )
        baseline = empty_loop(args.baseline, cfg.simulation.dt, cfg.realtime.spin)  # the loop's own preflight check
        with tempfile.TemporaryDirectory() as out:
            session = RealtimeSession(cfg, UdpDevice(f"udp://127.0.0.1:{port}", cfg), out_dir=out)
            t0 = time.perf_counter()
            result = session.run()
            wall = time.perf_counter() - t0
            c = load_cycles(os.path.join(out, "cycles.bin"))
        # after the session, against the same rig (now vented): the lean cycle's floor
        lean = lean_cycle(UdpDevice(f"udp://127.0.0.1:{port}", cfg), session, args.baseline)
        rt = result.realtime
        gaps = np.diff(c["deadline"] + c["lateness_us"] * 1e-6)
        res = {
            "date": time.strftime("%Y-%m-%d"),
            "machine": f"{os.cpu_count()} cores",
            "period_ms": cfg.simulation.dt * 1e3,
            "seconds": wall,
            "trials_completed": len(result.iterations),
            "supervisor": rt["supervisor"],
            "stop_reason": rt["stop_reason"],
            "cycles": rt["cycles"],
            "compute_us": rt.get("compute_us"),
            "cpu_us": rt.get("cpu_us"),
            "device_wait_us": rt.get("device_wait_us"),
            "jitter_us": rt.get("jitter_us"),
            "missed_deadlines": rt.get("missed_deadlines"),
            "missed_fraction": rt.get("missed_fraction"),
            "late_commands": rt.get("late_commands"),
            "deadlines_passed": rt.get("deadlines_passed"),
            "skipped_samples": rt.get("skipped_samples"),
            "device_stood_still": rt.get("device_stood_still"),
            "link": rt.get("link"),
            "pauses_over_20ms": int(np.sum(gaps > 0.02)),
            "baseline_empty_loop": baseline,
            "baseline_lean_cycle": lean,
            "rms_impedance_residual_first_last": [
                result.iterations[0]["rms_impedance_residual"],
                result.iterations[-1]["rms_impedance_residual"],
            ]
            if result.iterations
            else None,
            # per trial, and the median of the last five: one trial a pause hit does not say
            # where the learning is
            "rms_impedance_residual_per_trial": [
                [round(v, 2) for v in it["rms_impedance_residual"]] for it in result.iterations
            ],
            "overrides": args.overrides,
            "trials_not_learned": rt.get("trials_not_learned"),
            "skipped_samples_per_trial": rt.get("skipped_samples_per_trial"),
            "rms_impedance_residual_by_skipped": by_skipped(
                result.iterations, rt["skipped_samples_per_trial"], simulate(cfg).iterations
            )
            if result.iterations
            else None,
            "rms_impedance_residual_median_last5": np.median(
                [it["rms_impedance_residual"] for it in result.iterations[-5:]], axis=0
            )
            .round(2)
            .tolist()
            if result.iterations
            else None,
            "compute_us_by_phase": {
                name: dict(
                    zip(
                        ("p50", "p99"),
                        np.percentile(c["compute_us"][c["phase"] == ph], [50, 99]).round(1).tolist(),
                        strict=False,
                    )
                )
                for ph, name in ((0, "home"), (1, "trial"), (2, "rest"))
                if np.any(c["phase"] == ph)
            },
        }
    finally:
        rig.kill()
        rig.wait(10)
    if args.json:
        print(json.dumps(res, indent=2))
    else:
        c, j, b = res["compute_us"] or {}, res["jitter_us"] or {}, res["baseline_empty_loop"]
        print(
            f"{res['cycles']} cycles at {res['period_ms']:g} ms over {res['seconds']:.1f} s, "
            f"{res['trials_completed']} trials, supervisor {res['supervisor']}"
        )
        print(
            f"  cycle compute p50 {c.get('p50', float('nan')):.1f} us, p99 {c.get('p99', float('nan')):.1f} us, "
            f"max {c.get('max', float('nan')):.0f} us (wall); in CPU time p50 {res['cpu_us']['p50']:.1f}, "
            f"p99 {res['cpu_us']['p99']:.1f} us"
        )
        w = res["device_wait_us"] or {}
        print(
            f"  waiting for the rig's late samples (not in compute): p50 {w.get('p50', float('nan')):.1f} us, "
            f"p99 {w.get('p99', float('nan')):.1f} us"
        )
        print(
            f"  jitter p99 {j.get('p99', float('nan')):.0f} us; missed deadlines {res['missed_deadlines']} "
            f"({100 * (res['missed_fraction'] or 0):.2f} %: {res['late_commands']} commands sent after the next "
            f"deadline, {res['deadlines_passed']} deadlines passed in late wake-ups); trial samples skipped "
            f"{res['skipped_samples']}; cycles without a new sample from the rig {res['device_stood_still']}; "
            f"pauses over 20 ms {res['pauses_over_20ms']}"
        )
        print(
            f"  empty loop on this machine: missed {b['missed']} of {b['cycles']} ({100 * b['missed_fraction']:.2f} %),"
            f" lateness p99 {b['lateness_p99_us']:.0f} us, max {b['lateness_max_us']:.0f} us"
        )
        lc = res["baseline_lean_cycle"]
        print(
            f"  lean cycle (recv, header and tag check, one compiled law call, tagged send) on this machine: compute p50 "
            f"{lc['compute_p50_us']:.1f} us, p99 {lc['compute_p99_us']:.1f} us; missed {lc['missed']} of "
            f"{lc['cycles']} ({100 * lc['missed_fraction']:.2f} %)"
        )
        print(f"  link: {res['link']}")
        print(f"  compute by phase: {res['compute_us_by_phase']}")
        print(f"  RMS impedance residual per trial (N m): {res['rms_impedance_residual_per_trial']}")
        print(f"  median of the last five trials: {res['rms_impedance_residual_median_last5']}")
        print(
            f"  trial samples the rig took while the controller was paused, per trial: {res['skipped_samples_per_trial']}"
        )
        for name, g in (res["rms_impedance_residual_by_skipped"] or {}).items():
            print(
                f"  trials 6+ with {name} skipped: {len(g['trials'])}, median {g['link']} against the "
                f"simulation's same trials {g['simulation']}"
            )


if __name__ == "__main__":
    main()

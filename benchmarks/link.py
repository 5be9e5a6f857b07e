"""What authenticating the rig link costs: not a test.

    python benchmarks/link.py [--trials 3] [--rounds 2] [--json]
    python benchmarks/link.py --flood [--trials 3] [--rounds 2] [--rate 100000] [--priority P] [--json]

1. Per packet, in this process: building and tagging a command packet, and checking and opening
   a sensor packet (header, HMAC-SHA256 tag in constant time, payload), against the anchor of
   the same work with a CRC-32 in place of the HMAC (what an unauthenticated checksummed format
   pays). Median of 20 repeats of 20 000 calls each.
2. Per control cycle, against ``rehab-ilc rig serve --preset impedance`` in its own process:
   a real-time session (``--trials`` trials) with the link as it is, and one with the tag
   function replaced by that CRC-32 on both sides (the rig started with the same replacement),
   alternated ``--rounds`` times in this one run. Reported: the cycles' compute time (read ->
   supervisor -> law -> write, wall clock) and CPU time, p50 and p99, in microseconds, and the
   difference of the medians: what the link's authentication adds to a cycle.

3. ``--flood`` (instead of 1 and 2): the same session (with the HMAC) without a flood, and
   under a flood of wrong-key HELLOs from another local user (``nobody`` when run as root,
   :mod:`rehab_ilc.testing.flood`): ``--rate`` per second at the rig's handshake port and a
   tenth as many at its session port, its sender at niceness 19 (the CPU the machine has to
   spare) and at 0 (competing for the CPU with the controller, whose core it inherits),
   alternated ``--rounds`` times. Reported per variant: the cycles' compute time p50 / p99 and
   its ratio to the session without a flood under the same scheduling (the target: p99 within
   10 %), missed deadlines, the supervisor's state, the flood's achieved rate and what the rig
   dropped. With
   ``--priority P``, two more variants run the controller and the rig under ``SCHED_FIFO``
   (``realtime.priority = P``): without a flood, and with the flood's sender at niceness 0
   (``--fifo-only``: only these two). ``--spin S`` sets ``realtime.spin`` on both sides;
   ``--anywhere`` lets the flood's sender run on every core instead of inheriting this
   process's.

The supervisor's staleness, force and velocity limits and the rig's watchdog are relaxed (as in
``benchmarks/realtime.py``) so that a pause of the machine does not end a measurement.
Run it with nothing else running: the numbers are the machine's as much as the link's.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import timeit
import zlib

import numpy as np

from rehab_ilc.realtime import packets as P

_HMAC_TAG = P.tag


def _crc_tag(key, body) -> bytes:
    """The anchor: a CRC-32, padded to the tag's size (no key, no authentication)."""
    return zlib.crc32(body).to_bytes(4, "little") * 4


_PATCH = (
    "import zlib, rehab_ilc.realtime.packets as P; "
    "P.tag = lambda key, body: zlib.crc32(body).to_bytes(4, 'little') * 4; "
    "from rehab_ilc.cli import main; main()"
)


def per_packet() -> dict:
    key = P.MacKey(os.urandom(32))  # as the link holds its session key
    values, raw, truth = tuple(np.linspace(-1, 1, 10)), tuple(np.linspace(-1, 1, 6)), tuple(np.arange(20.0))
    out = {}
    for name, fn in (("hmac", _HMAC_TAG), ("crc32", _crc_tag)):
        P.tag = fn
        try:
            # flags 0; the link's counters: command seq 5, 6 accepted, 0 dropped
            sensor = P.encode_sensor(key, 7, 123, 0.5, values, raw, 0, (5, 6, 0), truth)

            def send():
                P.encode_command(key, 7, 123, 0.5, P.M_TORQUE, 1, 2, (1.0, 2.0, 0.0, 0.0))

            def receive(sensor=sensor):
                h, _ = P.header(sensor)
                if P.authentic(sensor, key, h.length):
                    P.decode(h, sensor)

            n = 20000
            out[name] = {
                label: float(np.median(timeit.repeat(f, number=n, repeat=20))) / n * 1e6
                for label, f in (("command_encode_and_tag_us", send), ("sensor_check_and_decode_us", receive))
            }
        finally:
            P.tag = _HMAC_TAG
    out["added_per_cycle_us"] = sum(out["hmac"].values()) - sum(out["crc32"].values())
    return out


def session(
    patched: bool,
    trials: int,
    flood: int | None = None,
    rate: int = 100_000,
    priority: int = 0,
    spin: float | None = None,
    anywhere: bool = False,
) -> dict:
    """One session against a new rig; ``flood``: None, or the niceness of a flood's sender (on
    every core with ``anywhere``, else on this process's); ``priority``, ``spin``:
    ``realtime.priority`` and ``realtime.spin`` of both the controller and the rig."""
    extra = [f"realtime.priority={priority}"] + ([] if spin is None else [f"realtime.spin={spin}"])
    from realtime import serve_rig  # benchmarks/realtime.py

    from rehab_ilc.io.config import load_config
    from rehab_ilc.realtime.device import UdpDevice
    from rehab_ilc.realtime.link import describe
    from rehab_ilc.realtime.loop import RealtimeSession
    from rehab_ilc.testing.flood import Flood

    proc, port = serve_rig(
        [sys.executable, "-c", _PATCH] if patched else [sys.executable, "-m", "rehab_ilc.cli"],
        "impedance",
        extra,
    )
    P.tag = _crc_tag if patched else _HMAC_TAG
    try:
        cfg = load_config(
            preset="impedance",
            overrides=[
                f"simulation.iterations={trials}",
                "safety.stale_cycles=200",
                "safety.max_skipped_samples=200",
                "safety.max_contact_force=100",
                "safety.max_velocity=40",
                "realtime.preflight=0",
                *extra,
            ],
        )
        attack = None if flood is None else Flood(port, describe(cfg), rate=rate, nice=flood, anywhere=anywhere)
        try:
            with tempfile.TemporaryDirectory() as out:
                r = RealtimeSession(cfg, UdpDevice(f"udp://127.0.0.1:{port}", cfg), out_dir=out).run()
        finally:
            sent = None if attack is None else attack.stop()
        rt = r.realtime
        out = {
            "trials": len(r.iterations),
            "supervisor": rt["supervisor"],
            "cycles": rt["cycles"],
            "compute_us": rt["compute_us"],
            "cpu_us": rt["cpu_us"],
            "missed_fraction": rt["missed_fraction"],
            "link": rt["link"],
        }
        if sent is not None:
            out["flood"] = {
                "sent": sent[0],
                "seconds": sent[1],
                "rate": sent[0] / sent[1],
                "as_nobody": attack.as_nobody,
            }
        return out
    finally:
        P.tag = _HMAC_TAG
        proc.kill()
        proc.wait(10)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=3)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--flood", action="store_true", help="the session with and without a flood of HELLOs")
    ap.add_argument("--rate", type=int, default=100_000, help="the flood's datagrams per second")
    ap.add_argument(
        "--priority",
        type=int,
        default=0,
        help="with --flood: also run controller and rig under SCHED_FIFO at this realtime.priority (needs root)",
    )
    ap.add_argument("--fifo-only", action="store_true", help="with --priority: only the SCHED_FIFO variants")
    ap.add_argument("--spin", type=float, default=None, help="realtime.spin of controller and rig (s)")
    ap.add_argument("--anywhere", action="store_true", help="the flood's sender on every core, not this process's")
    args = ap.parse_args(argv)
    import platform

    import numba

    machine = (
        f"{platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}, "
        f"numpy {np.__version__}, numba {numba.__version__}"
    )
    if args.flood:
        return flood_main(args, machine)
    res = {
        "machine": machine,
        "per_packet": per_packet(),
        "sessions": {"hmac": [], "crc32": []},
    }
    for _ in range(args.rounds):
        for name, patched in (("crc32", True), ("hmac", False)):
            res["sessions"][name].append(session(patched, args.trials))
    med = {
        name: {q: float(np.median([s["compute_us"][q] for s in runs])) for q in ("p50", "p99")}
        for name, runs in res["sessions"].items()
    }
    cpu = {
        name: {q: float(np.median([s["cpu_us"][q] for s in runs])) for q in ("p50", "p99")}
        for name, runs in res["sessions"].items()
    }
    res["cycle_compute_us"], res["cycle_cpu_us"] = med, cpu
    res["cycle_added_p50_us"] = med["hmac"]["p50"] - med["crc32"]["p50"]
    if args.json:
        print(json.dumps(res, indent=2))
        return
    pp = res["per_packet"]
    print(res["machine"])
    print(
        f"per packet (us): command encode+tag {pp['hmac']['command_encode_and_tag_us']:.2f} (CRC-32 anchor "
        f"{pp['crc32']['command_encode_and_tag_us']:.2f}); sensor check+decode {pp['hmac']['sensor_check_and_decode_us']:.2f} "
        f"(anchor {pp['crc32']['sensor_check_and_decode_us']:.2f}); added per cycle {pp['added_per_cycle_us']:.2f}"
    )
    for name in ("crc32", "hmac"):
        print(
            f"cycle compute, {name:5s}: p50 {med[name]['p50']:.1f} us, p99 {med[name]['p99']:.1f} us; CPU time p50 "
            f"{cpu[name]['p50']:.1f}, p99 {cpu[name]['p99']:.1f} us "
            f"({', '.join(str(s['trials']) + ' trials ' + s['supervisor'] for s in res['sessions'][name])})"
        )
    print(f"cycle compute added by the HMAC, p50: {res['cycle_added_p50_us']:.1f} us")


def flood_main(args, machine: str) -> None:
    # name -> (the flood sender's niceness or no flood, realtime.priority of controller and rig)
    variants: dict[str, tuple[int | None, int]] = {"none": (None, 0), "flood_nice19": (19, 0), "flood_nice0": (0, 0)}
    if args.priority:
        fifo = {"fifo_none": (None, args.priority), "fifo_flood_nice0": (0, args.priority)}
        variants = fifo if args.fifo_only else variants | fifo
    runs: dict = {name: [] for name in variants}
    for _ in range(args.rounds):
        for name, (nice, priority) in variants.items():
            runs[name].append(session(False, args.trials, nice, args.rate, priority, args.spin, args.anywhere))
    med = {
        name: {q: float(np.median([s["compute_us"][q] for s in rs])) for q in ("p50", "p99")}
        for name, rs in runs.items()
    }
    res = {
        "machine": machine,
        "sessions": runs,
        "cycle_compute_us": med,
        # each variant against the session without a flood under the same scheduling
        "p99_ratio_to_no_flood": {
            name: med[name]["p99"] / med["fifo_none" if name.startswith("fifo") else "none"]["p99"] for name in variants
        },
    }
    if args.json:
        print(json.dumps(res, indent=2))
        return
    print(machine)
    for name, rs in runs.items():
        floods = [s["flood"] for s in rs if "flood" in s]
        rate = f", flood {np.median([f['rate'] for f in floods]) / 1e3:.0f} k/s" if floods else ""
        print(
            f"{name:13s}: compute p50 {med[name]['p50']:.1f} us, p99 {med[name]['p99']:.1f} us "
            f"(x{res['p99_ratio_to_no_flood'][name]:.2f} of no flood); missed "
            f"{np.median([s['missed_fraction'] for s in rs]):.2%}{rate}; rig dropped "
            f"{int(np.median([s['link']['packets_dropped_by_rig'] for s in rs]))}; "
            + ", ".join(f"{s['trials']} trials {s['supervisor']}" for s in rs)
        )


if __name__ == "__main__":
    main()

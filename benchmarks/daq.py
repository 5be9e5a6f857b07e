"""What a control period costs through NI's client library and NI's gRPC protocol: the
NI-DAQmx backend (:class:`~rehab_ilc.realtime.daq.NidaqmxDevice`) against the DAQ twin in
another process, one read and one write per cycle, beside its anchor, the least one gRPC call
of that protocol costs here (``GetSystemInfoAttributeUInt32``, an empty call).

    python benchmarks/daq.py [--cycles 2000] [--json]

The twin's sample clock runs at the preset's 1 kHz on the wall clock (``--clock wall``): a
cycle longer than a period finds a new sample at once, so its time is the client's and the protocol's, not the clock's (the samples
the card took per cycle say how many periods one cycle spans). The shortest control period a
session through a gRPC device server can keep is about the cycle's p99 plus the law's own
time; a session on the local driver (``daq://local``) makes no remote call.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

import numpy as np

SET = ["--set", "device.daq.device='Dev1'"]


def _twin():
    args = [sys.executable, "-m", "rehab_ilc.cli", "rig", "serve", "--as", "daq", "--preset", "impedance-pam"]
    # the card's clock on the wall clock, as a real card's (the default, stepped, waits for the reads)
    proc = subprocess.Popen([*args, *SET, "--clock", "wall", "--port", "0"], stderr=subprocess.PIPE, text=True)
    for line in proc.stderr:
        if "on grpc 127.0.0.1:" in line:
            return proc, int(line.rsplit(":", 1)[1])
    raise RuntimeError("the DAQ twin did not start")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cycles", type=int, default=2000)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()

    import grpc
    from nidaqmx._stubs import nidaqmx_pb2, nidaqmx_pb2_grpc

    from rehab_ilc.io.config import load_config
    from rehab_ilc.realtime.daq import NidaqmxDevice
    from rehab_ilc.realtime.device import Command
    from rehab_ilc.realtime.packets import M_PRESSURE

    proc, port = _twin()
    try:
        address = f"127.0.0.1:{port}"
        channel = grpc.insecure_channel(address)
        stub = nidaqmx_pb2_grpc.NiDAQmxStub(channel)
        ask = nidaqmx_pb2.GetSystemInfoAttributeUInt32Request(attribute_raw=0x1272)
        for _ in range(200):
            stub.GetSystemInfoAttributeUInt32(ask)
        empty = []
        for _ in range(args.cycles):
            t = time.perf_counter()
            stub.GetSystemInfoAttributeUInt32(ask)
            empty.append(time.perf_counter() - t)
        channel.close()

        cfg = load_config(preset="impedance-pam", overrides=[s for s in SET if s != "--set"])
        dev = NidaqmxDevice(cfg, address=address)
        dev.open()
        cmd = Command(M_PRESSURE, np.full(4, 1.0))
        cycles, seqs = [], []
        try:
            for _ in range(200):
                dev.read()
                dev.write(cmd)
            for _ in range(args.cycles):
                t = time.perf_counter()
                m = dev.read()
                dev.write(cmd)
                cycles.append(time.perf_counter() - t)
                seqs.append(m.seq)
        finally:
            dev.close()
    finally:
        proc.terminate()
        proc.wait(10)
    c, e = np.array(cycles) * 1e6, np.array(empty) * 1e6
    res = {
        "cycle_us_median": float(np.median(c)),
        "cycle_us_p99": float(np.percentile(c, 99)),
        "empty_rpc_us_median": float(np.median(e)),
        "cycle_over_empty_rpc": float(np.median(c) / np.median(e)),
        "samples_per_cycle": float(np.mean(np.diff(seqs))),
        "cycles": args.cycles,
        "machine": f"{os.cpu_count()} cores",
    }
    if args.json:
        print(json.dumps(res, indent=2))
        return
    print(f"NidaqmxDevice read + write against the DAQ twin over NI's gRPC ({args.cycles} cycles, {res['machine']})")
    print(f"  cycle: median {res['cycle_us_median']:.0f} us, p99 {res['cycle_us_p99']:.0f} us")
    print(f"  anchor, one empty gRPC call: median {res['empty_rpc_us_median']:.0f} us")
    print(
        f"  cycle / empty call: {res['cycle_over_empty_rpc']:.2f}; card samples per cycle: {res['samples_per_cycle']:.2f}"
    )


if __name__ == "__main__":
    main()

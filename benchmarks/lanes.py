"""Whether numba vectorises the arm's RK4 step across members (SIMD lanes), and what it buys.

The lane form holds every lane's quantities in one 2-D array, quantity x lane (lanes last):
the state q, q' (rows 0-3), the carried sines and cosines (4-9), the held net torque (10-11),
the arm's dynamic constants (12-16) and the largest angle increment seen (17). The loop over
the lanes calls no libm: the stages' sines and cosines are rotated by the same series the
package uses (``models.arm.rotate`` without its libm branch; a lane whose increment passed
``ROTATE_MAX`` would be redone apart, and the run checks none did). Against it, the package's
own scalar step, one member after another (``core.plant.rk4_step`` on an arm with a torque
actuator and no patient). The two must agree bit for bit.

LLVM vectorises the lane loop only when it may check at run time that the rows it writes do
not overlap those it reads. Its default limit on those checks is below what the step's
eighteen rows need ("loop not vectorized: too many memory checks needed"), so the lane form is
measured twice, each in its own process: with LLVM's defaults, and with the limit raised
(``--runtime-memory-check-threshold``, set through llvmlite before anything compiles).

Run: ``python benchmarks/lanes.py [--json] [--lanes 256] [--steps 400]``.
"""

from __future__ import annotations

import argparse
import json
import re
import subprocess
import sys
import time

THRESHOLD = 256  # LLVM's runtime alias checks allowed per loop (its default is 8)


def _measure(lanes: int, steps: int, raised: bool) -> dict:
    if raised:
        import llvmlite.binding as llvm

        llvm.set_option("", f"--runtime-memory-check-threshold={THRESHOLD}")
        llvm.set_option("", f"--vectorize-memory-check-threshold={THRESHOLD}")
    import numpy as np
    from numba import njit

    from rehab_ilc.core.plant import N_STATE, TRIG_SIZE, rk4_step
    from rehab_ilc.io.config import load_config
    from rehab_ilc.models import arm
    from rehab_ilc.models.arm import chain_trig, forward_dynamics_trig
    from rehab_ilc.simulation.member import Member

    # the series of models.arm.rotate, its coefficients
    S3, S5, S7, C4, C6, C8 = arm._S3, arm._S5, arm._S7, arm._C4, arm._C6, arm._C8

    @njit(inline="always")
    def rot(c, s, d):
        d2 = d * d
        sd = d + d * d2 * (S3 + d2 * (S5 + d2 * S7))
        cm1 = d2 * (-0.5 + d2 * (C4 + d2 * (C6 + d2 * C8)))
        return c + (c * cm1 - s * sd), s + (s * cm1 + c * sd)

    @njit(inline="always")
    def accel(d0, d1, d2, d3, d4, c0, c1, s1, c01, v0, v1, t0, t1):
        # the package's own accelerations, on one lane's scalars
        return forward_dynamics_trig((d0, d1, d2, d3, d4), c0, c1, s1, c01, v0, v1, t0, t1)

    @njit(error_model="numpy")
    def rk4_lanes(S, h):
        w = 0.5 * h
        g = h / 6.0
        for ln in range(S.shape[1]):
            d0, d1, d2, d3, d4 = S[12, ln], S[13, ln], S[14, ln], S[15, ln], S[16, ln]
            q0, q1, v0, v1 = S[0, ln], S[1, ln], S[2, ln], S[3, ln]
            c0, s0, c1, s1, c01 = S[4, ln], S[5, ln], S[6, ln], S[7, ln], S[8, ln]
            t0, t1 = S[10, ln], S[11, ln]
            a0, a1 = accel(d0, d1, d2, d3, d4, c0, c1, s1, c01, v0, v1, t0, t1)
            e0, f0 = rot(c0, s0, w * v0)
            e1, f1 = rot(c1, s1, w * v1)
            v0b, v1b = v0 + w * a0, v1 + w * a1
            b0, b1 = accel(d0, d1, d2, d3, d4, e0, e1, f1, e0 * e1 - f0 * f1, v0b, v1b, t0, t1)
            e0, f0 = rot(c0, s0, w * v0b)
            e1, f1 = rot(c1, s1, w * v1b)
            v0c, v1c = v0 + w * b0, v1 + w * b1
            k0, k1 = accel(d0, d1, d2, d3, d4, e0, e1, f1, e0 * e1 - f0 * f1, v0c, v1c, t0, t1)
            e0, f0 = rot(c0, s0, h * v0c)
            e1, f1 = rot(c1, s1, h * v1c)
            v0d, v1d = v0 + h * k0, v1 + h * k1
            l0, l1 = accel(d0, d1, d2, d3, d4, e0, e1, f1, e0 * e1 - f0 * f1, v0d, v1d, t0, t1)
            n0 = q0 + g * (v0 + 2.0 * v0b + 2.0 * v0c + v0d)
            n1 = q1 + g * (v1 + 2.0 * v1b + 2.0 * v1c + v1d)
            S[0, ln] = n0
            S[1, ln] = n1
            S[2, ln] = v0 + g * (a0 + 2.0 * b0 + 2.0 * k0 + l0)
            S[3, ln] = v1 + g * (a1 + 2.0 * b1 + 2.0 * k1 + l1)
            e0, f0 = rot(c0, s0, n0 - q0)
            e1, f1 = rot(c1, s1, n1 - q1)
            S[4, ln] = e0
            S[5, ln] = f0
            S[6, ln] = e1
            S[7, ln] = f1
            S[8, ln] = e0 * e1 - f0 * f1
            S[9, ln] = f0 * e1 + e0 * f1
            S[17, ln] = max(S[17, ln], abs(h * v0c), abs(h * v1c), abs(n0 - q0), abs(n1 - q1))

    @njit
    def run_lanes(S, h, steps):
        for _ in range(steps):
            rk4_lanes(S, h)

    @njit
    def run_scalar(plants, X, U, h, steps, k, xt, force, trig):
        for ln in range(X.shape[1]):
            x = X[:, ln].copy()
            trig[:] = np.nan  # matches no state: the first step takes libm's, as a trial's first sample
            u = (U[0, ln], U[1, ln])
            plant = plants[ln]
            for _ in range(steps):
                rk4_step(plant, x, u, (0.0, 0.0, 0.0, 0.0), h, k, xt, force, trig)
            X[:, ln] = x

    rng = np.random.default_rng(0)
    h = 1e-3
    masses = rng.uniform(0.8, 1.2, (lanes, 2))
    from numba import typed

    base = load_config(preset="robust")
    plants = typed.List([Member(base.replace(**{"arm.masses": [float(m[0]), float(m[1])]})).plant for m in masses])
    X0 = np.zeros((N_STATE, lanes))
    X0[0] = rng.uniform(-1.0, 1.0, lanes)
    X0[1] = rng.uniform(0.0, 1.5, lanes)
    X0[2:4] = rng.uniform(-1.0, 1.0, (2, lanes))
    U = np.vstack([rng.uniform(-2.0, 2.0, lanes), rng.uniform(-1.0, 1.0, lanes)])
    S0 = np.zeros((18, lanes))
    S0[0:4] = X0[0:4]
    for ln in range(lanes):
        S0[4:10, ln] = chain_trig(X0[0, ln], X0[1, ln])
        S0[12:17, ln] = plants[ln].arm_dyn
    S0[10:12] = U
    k, xt, force, trig = np.empty((4, N_STATE)), np.empty(N_STATE), np.empty(2), np.empty(TRIG_SIZE)

    S = S0.copy()
    run_lanes(S, h, steps)
    X = X0.copy()
    run_scalar(plants, X, U, h, steps, k, xt, force, trig)
    equal = bool(np.array_equal(S[0:4], X[0:4]))
    in_series = bool(S[17].max() <= arm.ROTATE_MAX)

    def best(fn, rounds=7):
        t = float("inf")
        for _ in range(rounds):
            t0 = time.perf_counter()
            fn()
            t = min(t, time.perf_counter() - t0)
        return t

    t_lanes = best(lambda: run_lanes(S0.copy(), h, steps))
    t_scalar = best(lambda: run_scalar(plants, X0.copy(), U, h, steps, k, xt, force, trig))
    asm = "".join(rk4_lanes.inspect_asm().values())
    return {
        "raised_threshold": raised,
        "lanes": lanes,
        "steps": steps,
        "lane_ns_per_member_step": t_lanes / (lanes * steps) * 1e9,
        "scalar_ns_per_member_step": t_scalar / (lanes * steps) * 1e9,
        "speedup": t_scalar / t_lanes,
        "packed_divisions": len(re.findall(r"\bvdivpd\b", asm)),
        "bit_equal": equal,
        "increments_within_series": in_series,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--lanes", type=int, default=256)
    ap.add_argument("--steps", type=int, default=400)
    ap.add_argument("--child", choices=["default", "raised"], help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.child:
        print(json.dumps(_measure(a.lanes, a.steps, a.child == "raised")))
        return
    runs = []
    for mode in ("default", "raised"):  # each in a process of its own: LLVM's options are global
        out = subprocess.run(
            [sys.executable, __file__, "--child", mode, "--lanes", str(a.lanes), "--steps", str(a.steps)],
            capture_output=True,
            text=True,
            check=True,
        )
        runs.append(json.loads(out.stdout.strip().splitlines()[-1]))
    if a.json:
        print(json.dumps(runs, indent=1))
        return
    for r in runs:
        print(
            f"{'raised' if r['raised_threshold'] else 'LLVM default'} alias-check limit: lane form "
            f"{r['lane_ns_per_member_step']:.1f} ns per member-step, the package's scalar step "
            f"{r['scalar_ns_per_member_step']:.1f} ns: {r['speedup']:.2f}x; packed divisions in the "
            f"lane loop: {r['packed_divisions']}; bit for bit equal: {r['bit_equal']}"
        )


if __name__ == "__main__":
    main()

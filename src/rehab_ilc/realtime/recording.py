"""What the real-time loop writes as it goes, so that a crash of either process loses at most
the trial in progress:

* ``cycles.bin``: an append-only log of every cycle (fixed records of float64, layout
  :data:`CYCLE_FIELDS`), written in blocks of :data:`FLUSH_CYCLES` cycles and at the end of
  every trial, each block flushed to the operating system (a killed controller loses at most
  the last block; a killed rig loses nothing here). :func:`load_cycles` reads it back.
* ``events.jsonl``: one JSON line per event (supervisor stops, yields, trial ends), flushed
  at once.
* ``trials/trial_NNNN.npz``: each finished trial's full log and metrics, written to a temporary
  file and renamed (atomic), fsynced during the rest that follows it.
* at the end (or after a stop): ``config.toml``, ``summary.json``, ``results.nc`` as
  ``rehab-ilc simulate`` writes them. If the controller was killed before, :func:`recover`
  rebuilds those from ``trials/`` and ``events.jsonl`` (``rehab-ilc rig recover DIR``).
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

CYCLE_FIELDS = ("cycle", "phase", "trial", "sample", "deadline", "lateness_us", "compute_us", "seq",
                "q1", "q2", "qd1", "qd2", "p1", "p2", "p3", "p4", "f_x", "f_y",
                "cmd_mode", "cmd1", "cmd2", "cmd3", "cmd4", "supervisor", "flags", "skipped", "device_wait_us")
N_FIELDS = len(CYCLE_FIELDS)
FIELD = {name: i for i, name in enumerate(CYCLE_FIELDS)}
FLUSH_CYCLES = 50
PHASES = {"home": 0, "trial": 1, "rest": 2, "stopped": 3}


class Recorder:
    def __init__(self, out_dir):
        self.out = Path(out_dir)
        (self.out / "trials").mkdir(parents=True, exist_ok=True)
        self.cycles = open(self.out / "cycles.bin", "ab", buffering=0)
        self.events = open(self.out / "events.jsonl", "a", buffering=1)
        self.block = np.zeros((FLUSH_CYCLES, N_FIELDS))
        self.used = 0
        self.pending_sync: list[Path] = []

    def row(self) -> np.ndarray:
        """The next cycle's record, to fill in place (flushed in blocks)."""
        if self.used == FLUSH_CYCLES:
            self.flush()
        r = self.block[self.used]
        self.used += 1
        return r

    def flush(self) -> None:
        if self.used:
            self.cycles.write(self.block[:self.used].tobytes())
            self.used = 0

    def event(self, e: dict) -> None:
        self.events.write(json.dumps(e) + "\n")

    def trial(self, log, metrics: dict | None) -> Path:
        """The finished trial's log (``TrialLog``) and metrics, atomically."""
        path = self.out / "trials" / f"trial_{log.k:04d}.npz"
        tmp = path.with_suffix(".tmp.npz")
        arrays = {name: getattr(log, name) for name in log._BUFFERS}
        np.savez(tmp, **arrays, u_ff=log.u_ff, k=log.k, stiffness_factor=log.stiffness_factor,
                 completed=log.completed, metrics=json.dumps(metrics))
        os.replace(tmp, path)
        self.pending_sync.append(path)
        return path

    def sync(self) -> None:
        """fsync what was written since the last call (during a rest: it can take milliseconds)."""
        self.flush()
        os.fsync(self.cycles.fileno())
        for p in self.pending_sync:
            fd = os.open(p, os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
        self.pending_sync.clear()

    def close(self) -> None:
        self.flush()
        self.cycles.close()
        self.events.close()


def load_cycles(path):
    """``cycles.bin`` as a dict of 1-D arrays by field name (a partial last record is ignored)."""
    raw = np.fromfile(Path(path), dtype=np.float64)
    rows = raw[: raw.size // N_FIELDS * N_FIELDS].reshape(-1, N_FIELDS)
    return {name: rows[:, i] for i, name in enumerate(CYCLE_FIELDS)}


def load_trials(out_dir):
    """The saved trials as ``(TrialLog list, metrics list)``, in trial order."""
    from ..simulation.session import TrialLog

    logs, metrics = [], []
    for path in sorted((Path(out_dir) / "trials").glob("trial_[0-9][0-9][0-9][0-9].npz")):
        with np.load(path) as z:
            log = TrialLog(**{name: z[name] for name in TrialLog._BUFFERS}, u_ff=z["u_ff"], k=int(z["k"]),
                           stiffness_factor=float(z["stiffness_factor"]), completed=bool(z["completed"]))
            logs.append(log)
            metrics.append(json.loads(str(z["metrics"])))
    return logs, metrics


def recover(out_dir, cfg=None):
    """Rebuild ``summary.json`` and ``results.nc`` of a run from what was saved as it went
    (after a crash of the controller): the finished trials and the events. Returns the
    :class:`~rehab_ilc.simulation.session.SessionResult`."""
    from ..io.config import load_config
    from ..io.results import write_outputs
    from ..simulation.session import SessionResult
    from ..trajectories import build_trajectory

    out = Path(out_dir)
    if cfg is None:
        if not (out / "config.toml").is_file():
            raise FileNotFoundError(f"{out}/config.toml: not found; is {out} a `rehab-ilc rig run` output?")
        cfg = load_config(out / "config.toml")
    logs, metrics = load_trials(out)
    events = []
    if (out / "events.jsonl").is_file():
        for line in (out / "events.jsonl").read_text().splitlines():
            try:
                events.append(json.loads(line))
            except json.JSONDecodeError:  # a line cut by the crash
                break
    from ..simulation.session import desired_force

    traj = build_trajectory(cfg.trajectory, cfg.simulation.dt)
    result = SessionResult(config=cfg, trajectory=traj, trials=logs, desired_force=desired_force(cfg, traj.t))
    result.iterations = [m for m in metrics if m is not None]
    result.events = events
    write_outputs(result, out, figures=False)
    return result

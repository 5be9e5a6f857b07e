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
  rebuilds those from ``trials/`` and ``events.jsonl`` (``rehab-ilc rig recover DIR``), adding
  what is missing and never replacing a file that holds as many trials.
"""

from __future__ import annotations

import json
import os
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

CYCLE_FIELDS = (
    "cycle",
    "phase",
    "trial",
    "sample",
    "deadline",
    "lateness_us",
    "compute_us",
    "seq",
    "q1",
    "q2",
    "qd1",
    "qd2",
    "p1",
    "p2",
    "p3",
    "p4",
    "f_x",
    "f_y",
    "cmd_mode",
    "cmd1",
    "cmd2",
    "cmd3",
    "cmd4",
    "supervisor",
    "flags",
    "skipped",
    "device_wait_us",
)
N_FIELDS = len(CYCLE_FIELDS)
FIELD = {name: i for i, name in enumerate(CYCLE_FIELDS)}
FLUSH_CYCLES = 50
PHASES = {"home": 0, "trial": 1, "rest": 2, "stopped": 3}


class Recorder:
    def __init__(self, out_dir) -> None:
        self.out = Path(out_dir)
        (self.out / "trials").mkdir(parents=True, exist_ok=True)
        # created, never appended to: a recording is never mixed with another run's
        try:
            self.cycles = open(self.out / "cycles.bin", "xb", buffering=0)
        except FileExistsError:
            raise FileExistsError(f"{self.out}: holds a recording already; record into a new directory") from None
        try:
            self.events = open(self.out / "events.jsonl", "x", buffering=1)
        except FileExistsError:
            self.cycles.close()
            raise FileExistsError(f"{self.out}: holds a recording already; record into a new directory") from None
        self.block = np.zeros((FLUSH_CYCLES, N_FIELDS))
        self.used = 0
        self.pending_sync: list[Path] = []

    def row(self) -> np.ndarray:
        """The next cycle's record, to fill in place (flushed in blocks).

        Returns
        -------
        numpy.ndarray
            (N_FIELDS,) a row of the block, in the layout :data:`CYCLE_FIELDS`; it keeps what
            it held before (the loop sets it to NaN first).
        """
        if self.used == FLUSH_CYCLES:
            self.flush()
        r = self.block[self.used]
        self.used += 1
        return r

    def flush(self) -> None:
        if self.used:
            self.cycles.write(self.block[: self.used].tobytes())
            self.used = 0

    def event(self, e: dict) -> None:
        self.events.write(json.dumps(e) + "\n")

    def trial(self, log, metrics: dict | None) -> Path:
        """The finished trial's log and metrics, atomically (fsynced by the next :meth:`sync`).

        Parameters
        ----------
        log : TrialLog
            The trial's log (its buffers, ``u_ff``, ``k``, ``stiffness_factor``, ``completed``).
        metrics : dict or None
            The trial's metrics (None: a trial that did not complete), stored as JSON.

        Returns
        -------
        pathlib.Path
            The file written, ``trials/trial_NNNN.npz``.
        """
        path = self.out / "trials" / f"trial_{log.k:04d}.npz"
        tmp = path.with_suffix(".tmp.npz")
        arrays = {name: getattr(log, name) for name in log._BUFFERS}
        np.savez(
            tmp,
            **arrays,
            u_ff=log.u_ff,
            k=log.k,
            stiffness_factor=log.stiffness_factor,
            completed=log.completed,
            metrics=json.dumps(metrics),
        )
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
    """``cycles.bin`` as a dict of 1-D arrays by field name (a partial last record is ignored).

    Parameters
    ----------
    path : path-like
        The ``cycles.bin`` file.

    Returns
    -------
    dict of str to numpy.ndarray
        One array per name of :data:`CYCLE_FIELDS`, a value per cycle.
    """
    raw = np.fromfile(Path(path), dtype=np.float64)
    rows = raw[: raw.size // N_FIELDS * N_FIELDS].reshape(-1, N_FIELDS)
    return {name: rows[:, i] for i, name in enumerate(CYCLE_FIELDS)}


def load_trials(out_dir):
    """The saved trials as ``(TrialLog list, metrics list)``, in trial order.

    Parameters
    ----------
    out_dir : path-like
        The recording's directory (its ``trials/trial_NNNN.npz`` are read).

    Returns
    -------
    tuple of list
        ``(logs, metrics)``: the :class:`~rehab_ilc.simulation.result.TrialLog` of each trial,
        and its metrics (a dict, or None for a trial that did not complete).
    """
    from ..simulation.result import TrialLog

    logs, metrics = [], []
    for path in sorted((Path(out_dir) / "trials").glob("trial_[0-9][0-9][0-9][0-9].npz")):
        with np.load(path) as z:
            log = TrialLog(
                **{name: z[name] for name in TrialLog._BUFFERS},
                u_ff=z["u_ff"],
                k=int(z["k"]),
                stiffness_factor=float(z["stiffness_factor"]),
                completed=bool(z["completed"]),
            )
            logs.append(log)
            metrics.append(json.loads(str(z["metrics"])))
    return logs, metrics


class RecoveryError(ValueError):
    """A directory cannot be recovered; the message names it and why."""


# why a summary rebuilt by recover() is marked interrupted
RECOVERED_REASON = (
    "the controller ended without writing its summary; rebuilt from trials/ and events.jsonl by rig recover"
)


@dataclass
class Recovery:
    """What :func:`recover` did: the session rebuilt from the recording, the files it wrote
    (none: the directory already held as much), and a one-line account of it."""

    result: object  # SessionResult
    written: list = field(default_factory=list)
    message: str = ""


def _read_summary(path: Path):
    """``summary.json`` as a dict, None if absent, ``False`` if it cannot be read as one."""
    if not path.is_file():
        return None
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return False
    return data if isinstance(data, dict) and isinstance(data.get("iterations"), list) else False


def _results_trials(path: Path):
    """How many trials (dimension ``k``) ``results.nc`` holds; None if absent, ``False`` if it
    cannot be read."""
    if not path.is_file():
        return None
    import netCDF4

    try:
        with netCDF4.Dataset(path, "r") as nc:
            return len(nc.dimensions["k"])
    except (OSError, KeyError, RuntimeError):
        return False


def _set_aside(path: Path) -> None:
    """Keep an unreadable file under another name instead of writing over it."""
    aside = path.with_name(path.name + ".unreadable")
    n = 1
    while aside.exists():
        n += 1
        aside = path.with_name(f"{path.name}.unreadable-{n}")
    os.replace(path, aside)


def _recording_config(out: Path, what: str, cfg):
    """The configuration of the recording in ``out`` (``cfg`` when given, else its
    config.toml), after checking that ``out`` is one; :class:`RecoveryError` naming what is
    missing, ``what`` saying what the directory must be."""
    from ..io.config import ConfigError, load_config

    if not out.is_dir():
        raise RecoveryError(f"DIR: {what}, got {out}, which is not a directory")
    missing = [
        name
        for name, present in (
            ("cycles.bin", (out / "cycles.bin").is_file()),
            ("events.jsonl", (out / "events.jsonl").is_file()),
            ("trials/", (out / "trials").is_dir()),
        )
        if not present
    ]
    if missing:
        kind = " (a `rehab-ilc simulate` or other finished result?)" if (out / "summary.json").is_file() else ""
        raise RecoveryError(f"DIR: {what}, got {out}, which has no {', '.join(missing)}{kind}")
    if cfg is None:
        if not (out / "config.toml").is_file():
            raise RecoveryError(
                f"DIR: {what} with its config.toml, got {out}, which has none; "
                f"the trials cannot be rebuilt without the configuration they ran"
            )
        try:
            cfg = load_config(out / "config.toml")
        except ConfigError as err:
            detail = str(err).removeprefix("CONFIG: ")
            raise RecoveryError(f"DIR: {what} with a config.toml that loads, got {out}/config.toml: {detail}") from None
    return cfg


def recover(out_dir, cfg=None) -> Recovery:
    """Rebuild ``summary.json`` and ``results.nc`` of an interrupted ``rehab-ilc rig run``
    (a crash or a kill of the controller) from what it saved as it went: the finished trials
    and the events.

    Only adds: a file that already holds at least as many completed trials as ``trials/`` is
    left as it is (both: nothing to recover); a rebuilt summary keeps the existing one's
    ``realtime`` block and is marked ``interrupted`` (:data:`RECOVERED_REASON`); an unreadable
    file is renamed ``*.unreadable``, not written over. Each file is replaced in one step.

    Parameters
    ----------
    out_dir : path-like
        The recording: a directory with ``cycles.bin``, ``events.jsonl``, ``trials/`` and (unless
        ``cfg`` is given) a ``config.toml`` that loads.
    cfg : Config, optional
        The configuration the recording ran (default: its ``config.toml``).

    Returns
    -------
    Recovery
        The session rebuilt, the files written and a one-line account.

    Raises
    ------
    RecoveryError
        ``out_dir`` is not such a recording, its configuration does not load, or its trials
        cannot be read; nothing is touched.
    """
    from ..io.results import write_results, write_summary
    from ..simulation.build import desired_force
    from ..simulation.result import SessionResult
    from ..trajectories import build_trajectory

    out = Path(out_dir)
    what = "must be the --out directory of an interrupted `rehab-ilc rig run` (cycles.bin, events.jsonl, trials/)"
    cfg = _recording_config(out, what, cfg)
    try:
        logs, metrics = load_trials(out)
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as err:
        raise RecoveryError(f"DIR: {what} with readable trials/, got {out}/trials: {err}") from None
    events = []
    if (out / "events.jsonl").is_file():
        for line in (out / "events.jsonl").read_text().splitlines():
            try:
                events.append(json.loads(line))
            except json.JSONDecodeError:  # a line cut by the crash
                break
    traj = build_trajectory(cfg.trajectory, cfg.simulation.dt)
    result = SessionResult(config=cfg, trajectory=traj, trials=logs, desired_force=desired_force(cfg, traj.t))
    result.iterations = [m for m in metrics if m is not None]
    result.events = events
    n = len(result.iterations)

    old = _read_summary(out / "summary.json")
    old_n = len(old["iterations"]) if old else None
    held = _results_trials(out / "results.nc")
    written, kept = [], []
    if old_n is not None and old_n >= n:
        kept.append(f"summary.json holds {old_n} completed trial(s)")
    else:
        if old is False:
            _set_aside(out / "summary.json")
        if old:  # fewer trials than were saved: rebuilt, with what the old one knew of the link
            result.realtime = old.get("realtime")
            before = old.get("interrupted_reason")
            result.interrupted = (
                f"summary.json held {old_n} of the {n} completed trials; rebuilt from trials/ and "
                f"events.jsonl by rig recover" + (f" (it said: {before})" if before else "")
            )
        else:
            result.interrupted = RECOVERED_REASON
        write_summary(result, out)
        written.append("summary.json")
    if held is not None and held is not False and held >= n:
        kept.append(f"results.nc holds {held}")
    else:
        if held is False:
            _set_aside(out / "results.nc")
        write_results(result, out)
        written.append("results.nc")
    if not written:
        message = f"nothing to recover: {' and '.join(kept)}, as many as trials/ has ({n}); {out} left as it was"
    else:
        message = f"recovered {n} trial(s) into {out}/{' and '.join(written)}"
        if kept:
            message += f" ({'; '.join(kept)}, as many as trials/: left as it was)"
    return Recovery(result, written, message)

"""Lab Streaming Layer outlets of the real-time loop (optional: ``pip install "rehab_ilc[lsl]"``).

Two streams, so that a lab's recorder (LabRecorder, or any LSL inlet) takes them next to its
EMG, EEG or motion capture, on LSL's clock:

* ``<name>_state`` (type ``"Control"``): per cycle, the measured ``q1, q2`` (rad), ``qd1, qd2``
  (rad/s), the pressures ``p1..p4`` (bar), the command ``cmd1..cmd4`` (valve pressures in bar,
  or torques in N m in the first two), the command's mode, the phase (0 home, 1 trial, 2 rest,
  3 stopped), trial and sample, and the supervisor's state (0 running, 1 stopped, 2 armed);
* ``<name>_force`` (type ``"Force"``): the measured contact force ``f_x, f_y`` (N).

Samples are stamped with the cycle's deadline on LSL's ``local_clock`` and pushed in chunks of
``chunk`` cycles (a push per cycle costs about 6 us from Python; a chunk of 10 adds at most
10 ms of latency to the stream and nothing to the cycle's deadline). Nothing here can stop the
loop: a failing push is counted and the stream goes on.
"""

from __future__ import annotations

import numpy as np

STATE_CHANNELS = (
    "q1",
    "q2",
    "qd1",
    "qd2",
    "p1",
    "p2",
    "p3",
    "p4",
    "cmd1",
    "cmd2",
    "cmd3",
    "cmd4",
    "cmd_mode",
    "phase",
    "trial",
    "sample",
    "supervisor",
)
FORCE_CHANNELS = ("f_x", "f_y")
UNITS = {
    "q1": "radians",
    "q2": "radians",
    "qd1": "radians/second",
    "qd2": "radians/second",
    **{f"p{c}": "bar" for c in range(1, 5)},
    "f_x": "newtons",
    "f_y": "newtons",
}


def _import_pylsl():
    try:
        import pylsl
    except ImportError as err:  # pragma: no cover - depends on the environment
        raise ImportError(
            "realtime.lsl: the Lab Streaming Layer outlet needs pylsl "
            '(pip install "rehab_ilc[lsl]" or pip install pylsl)'
        ) from err
    return pylsl


def _info(pylsl, name, kind, channels, rate, source_id):
    info = pylsl.StreamInfo(name, kind, len(channels), rate, "double64", source_id)
    chans = info.desc().append_child("channels")
    for label in channels:
        ch = chans.append_child("channel")
        ch.append_child_value("label", label)
        if label in UNITS:
            ch.append_child_value("unit", UNITS[label])
    info.desc().append_child_value("manufacturer", "rehab_ilc")
    return info


class LslOutlet:
    """The loop's state and force streams. ``push`` once per cycle; ``close`` at the end.

    Parameters
    ----------
    name : str
        The streams' name prefix: ``<name>_state`` and ``<name>_force``.
    dt : float
        The control period (s): the streams' nominal rate is ``1/dt``.
    source_id : str
        The streams' LSL source id prefix: ``<source_id>_state``, ``<source_id>_force``.
    chunk : int, optional
        Cycles pushed at once (a chunk of 10 adds at most 10 ms of latency to the stream).

    Raises
    ------
    ImportError
        pylsl is not installed.
    """

    def __init__(self, name: str, dt: float, source_id: str, chunk: int = 10):
        pylsl = _import_pylsl()
        self._pylsl = pylsl
        rate = 1.0 / dt
        self.state = pylsl.StreamOutlet(
            _info(pylsl, f"{name}_state", "Control", STATE_CHANNELS, rate, f"{source_id}_state"), chunk
        )
        self.force = pylsl.StreamOutlet(
            _info(pylsl, f"{name}_force", "Force", FORCE_CHANNELS, rate, f"{source_id}_force"), chunk
        )
        self.chunk = chunk
        self.buf_state = np.zeros((chunk, len(STATE_CHANNELS)))
        self.buf_force = np.zeros((chunk, len(FORCE_CHANNELS)))
        self.stamps = [0.0] * chunk
        self.used = 0
        self.pushed = 0
        self.failed = 0
        self.clock0: float | None = None  # LSL's clock at the loop's t0 (s)

    def clock(self) -> float:
        """LSL's clock now (s).

        Returns
        -------
        float
            ``pylsl.local_clock()`` (s).
        """
        return self._pylsl.local_clock()

    def push(self, deadline: float, meas, cmd, phase: int, trial: int, sample: int, supervisor: int) -> None:
        """One cycle, stamped ``clock0 + deadline`` (``clock0``: LSL's clock at the loop's t0, set
        by the loop; taken from the first push if it was not).

        Parameters
        ----------
        deadline : float
            The cycle's deadline (s since the loop's t0).
        meas : Measurement or None
            The cycle's measurement; None (nothing measured yet): NaN in its channels.
        cmd : Command
            The cycle's command (mode and four values).
        phase : int
            The phase: 0 home, 1 trial, 2 rest, 3 stopped.
        trial : int
            The trial (1-based; 0 outside trials).
        sample : int
            The sample within the trial (or the phase).
        supervisor : int
            The supervisor's state: 0 running, 1 stopped, 2 armed.
        """
        if self.clock0 is None:
            self.clock0 = self.clock() - deadline
        r = self.buf_state[self.used]
        if meas is None:
            r[0:8] = np.nan
            self.buf_force[self.used] = np.nan
        else:
            r[0:2], r[2:4], r[4:8] = meas.q, meas.qd, meas.pressure
            self.buf_force[self.used] = meas.force
        r[8:12] = cmd.values
        r[12], r[13], r[14], r[15], r[16] = cmd.mode, phase, trial, sample, supervisor
        self.stamps[self.used] = self.clock0 + deadline
        self.used += 1
        if self.used == self.chunk:
            self.flush()

    def flush(self) -> None:
        if not self.used:
            return
        n, stamps = self.used, self.stamps[: self.used]
        self.used = 0
        try:
            self.state.push_chunk(self.buf_state[:n], stamps)
            self.force.push_chunk(self.buf_force[:n], stamps)
            self.pushed += n
        except Exception:  # noqa: BLE001 - a lab stream must never stop the arm's loop
            self.failed += n

    def close(self) -> dict:
        """Push what is left. The outlets stay open until this object goes (LSL sends in the
        background: closing them at once could cut the last chunks off a recorder).

        Returns
        -------
        dict
            ``{"samples": ..., "failed": ...}`` for the summary: the cycles pushed, and those
            whose push failed.
        """
        self.flush()
        return {"samples": self.pushed, "failed": self.failed}

"""``rehab-ilc rig serve`` in its own process on a free port, for tests that run sessions
against the rig over UDP on loopback, or against the DAQ twin over NI's gRPC protocol (not for
applications)."""

import re
import subprocess
import sys
import threading
import time


class Rig:
    """``rehab-ilc rig serve`` on a free port; its event lines collected as they come.

    The server's standard error lines are collected in ``lines``; ``port`` and ``url`` are
    where it serves, read from its ``serving:`` line.

    Parameters
    ----------
    *overrides : str
        ``dotted.key=value`` items, each passed as ``--set``.
    preset : str, optional
        The server's ``--preset``.
    as_ : {"udp", "daq"}, optional
        ``--as``: the project's rig (``udp://`` URL) or the DAQ twin (``daq://`` URL).
    extra : sequence of str, optional
        More arguments of ``rig serve`` (e.g. ``["--clock", "wall"]``).

    Raises
    ------
    RuntimeError
        The server did not report where it serves within 60 s (the message holds its lines).
    """

    def __init__(self, *overrides, preset="impedance", as_="udp", extra=()):
        args = [sys.executable, "-m", "rehab_ilc.cli", "rig", "serve", "--preset", preset, "--port", "0"]
        args += ["--as", as_, *extra]
        serving = r"serving: udp://127\.0\.0\.1:(\d+)" if as_ == "udp" else r"on grpc 127\.0\.0\.1:(\d+)"
        for o in overrides:
            args += ["--set", o]
        self.proc = subprocess.Popen(args, stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True)
        self.lines: list[str] = []
        self.port = None
        ready = threading.Event()

        def pump():
            for line in self.proc.stderr:
                self.lines.append(line.rstrip())
                m = re.search(serving, line)
                if m:
                    self.port = int(m.group(1))
                    ready.set()

        threading.Thread(target=pump, daemon=True).start()
        if not ready.wait(60):
            self.kill()
            raise RuntimeError("rig did not start: " + "\n".join(self.lines))
        self.url = f"{as_}://127.0.0.1:{self.port}"

    def wait_for(self, pattern, timeout=5.0, nth=1):
        """The ``nth`` collected line that matches ``pattern``, waiting for it to come.

        Parameters
        ----------
        pattern : str
            A regular expression, searched in each line (:func:`re.search`).
        timeout : float, optional
            The longest to wait (s).
        nth : int, optional
            Which match (1: the first; 2: the second, after an event that happened twice).

        Returns
        -------
        str
            The ``nth`` matching line.

        Raises
        ------
        AssertionError
            Fewer than ``nth`` lines matched within ``timeout`` (the message holds the lines).
        """
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            found = [line for line in list(self.lines) if re.search(pattern, line)]
            if len(found) >= nth:
                return found[nth - 1]
            time.sleep(0.01)
        raise AssertionError(f"fewer than {nth} rig lines matching {pattern!r} in: {self.lines}")

    def kill(self):
        """Kill the server if it still runs, wait for it and close its standard error."""
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait(10)
        if self.proc.stderr:
            self.proc.stderr.close()


def recovered_trials(out) -> int:
    """``rehab-ilc rig recover OUT`` in a process of its own, as after a controller killed
    mid-session; the trials it rebuilt, each with a finite RMS error.

    Parameters
    ----------
    out : path-like
        The killed session's output directory.

    Returns
    -------
    int
        The trials in the rebuilt ``results.nc``.

    Raises
    ------
    AssertionError
        The command failed (its standard error in the message), or a rebuilt trial's RMS error
        is not finite.
    """
    import numpy as np

    from ..io.results import open_results

    done = subprocess.run(
        [sys.executable, "-m", "rehab_ilc.cli", "rig", "recover", str(out)], capture_output=True, text=True, timeout=120
    )
    assert done.returncode == 0, done.stderr
    ds = open_results(f"{out}/results.nc")
    assert np.isfinite(ds["rms_error"].values).all()
    return int(ds.sizes["k"])

"""The loop's scheduling (``realtime.priority``): the session and the rig run under SCHED_FIFO
when asked, give the thread its own scheduling back, and a process that may not have the
priority is refused in one line before anything starts."""

import os
import shutil
import subprocess
import sys

import pytest

from rehab_ilc.io.config import ConfigError, load_config
from rehab_ilc.realtime.clock import may_take_priority, realtime_priority
from rehab_ilc.realtime.device import SimulatedDevice
from rehab_ilc.realtime.loop import RealtimeSession, check_realtime_config
from rehab_ilc.testing.rig import Rig

needs_fifo = pytest.mark.skipif(not may_take_priority(1), reason="this process may not use SCHED_FIFO")
# root without CAP_SYS_NICE (and with the rtprio limit 0 it has by default): a process that may
# not take a real-time priority, as any user's is
_WITHOUT_SYS_NICE = ["setpriv", "--inh-caps=-sys_nice", "--bounding-set=-sys_nice"]


@needs_fifo
def test_the_block_runs_under_sched_fifo_and_the_thread_gets_its_scheduling_back():
    before = os.sched_getscheduler(0), os.sched_getparam(0).sched_priority
    with realtime_priority(12):
        assert os.sched_getscheduler(0) == os.SCHED_FIFO
        assert os.sched_getparam(0).sched_priority == 12
    assert (os.sched_getscheduler(0), os.sched_getparam(0).sched_priority) == before
    with pytest.raises(ZeroDivisionError), realtime_priority(12):
        1 / 0  # noqa: B018 -- an error inside gives the scheduling back too
    assert (os.sched_getscheduler(0), os.sched_getparam(0).sched_priority) == before


@needs_fifo
def test_a_session_runs_its_cycles_under_the_priority_and_ends_with_the_callers_scheduling():
    cfg = load_config(
        preset="impedance",
        overrides=[
            "simulation.iterations=2",
            "realtime.rest=0.05",
            "realtime.run_up=0",
            "realtime.run_down=0",
            "realtime.preflight=0.05",
            "realtime.priority=20",
        ],
    )
    seen = []
    session = RealtimeSession(cfg, SimulatedDevice(cfg), realtime=True, home=False)
    session.progress = lambda k, m: seen.append((os.sched_getscheduler(0), os.sched_getparam(0).sched_priority))
    before = os.sched_getscheduler(0)
    result = session.run()
    assert len(result.iterations) == 2
    assert seen == [(os.SCHED_FIFO, 20)] * 2
    assert os.sched_getscheduler(0) == before != os.SCHED_FIFO
    # simulated back to back (not in real time) the scheduling is left alone
    session = RealtimeSession(cfg, SimulatedDevice(cfg), realtime=False, home=False)
    seen.clear()
    session.progress = lambda k, m: seen.append(os.sched_getscheduler(0))
    session.run()
    assert seen == [before] * 2


@needs_fifo
def test_the_rig_serves_under_its_own_configs_priority():
    rig = Rig("realtime.priority=30")
    try:
        assert os.sched_getscheduler(rig.proc.pid) == os.SCHED_FIFO
        assert os.sched_getparam(rig.proc.pid).sched_priority == 30
    finally:
        rig.kill()
    plain = Rig()
    try:
        assert os.sched_getscheduler(plain.proc.pid) != os.SCHED_FIFO
    finally:
        plain.kill()


def test_priority_outside_its_range_is_refused_naming_the_key():
    with pytest.raises(ConfigError, match=r"realtime.priority: .*less than or equal to 99, got 100"):
        load_config(preset="impedance", overrides=["realtime.priority=100"])
    with pytest.raises(ConfigError, match=r"realtime.priority: .*greater than or equal to 0, got -1"):
        load_config(preset="impedance", overrides=["realtime.priority=-1"])


@pytest.mark.skipif(os.geteuid() != 0 or shutil.which("setpriv") is None, reason="needs root and setpriv")
def test_a_priority_the_process_may_not_have_is_one_line_before_anything_starts(tmp_path):
    """Without the right to SCHED_FIFO, ``rig serve`` and ``rig run`` each end in one line naming
    the key, before a socket is opened or a directory made; ``realtime.priority = 0`` runs."""
    code = (
        "from rehab_ilc.io.config import load_config; from rehab_ilc.realtime.loop import check_realtime_config; "
        "check_realtime_config(load_config(preset='impedance', overrides=['realtime.priority=0'])); print('ok')"
    )
    ok = subprocess.run([*_WITHOUT_SYS_NICE, sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert ok.returncode == 0 and ok.stdout.strip() == "ok", ok.stderr
    out = tmp_path / "session"
    for args in (
        ["rig", "serve", "--preset", "impedance", "--port", "0", "--duration", "1"],
        ["rig", "run", "--preset", "impedance", "--out", str(out), "--rig", "udp://127.0.0.1:9"],
    ):
        p = subprocess.run(
            [*_WITHOUT_SYS_NICE, sys.executable, "-m", "rehab_ilc.cli", *args, "--set", "realtime.priority=50"],
            capture_output=True,
            text=True,
            timeout=120,
        )
        lines = p.stderr.strip().splitlines()
        assert p.returncode == 2 and len(lines) == 1, p.stderr
        assert lines[0].startswith("error: realtime.priority: this process may not run under SCHED_FIFO at 50"), lines
        assert "CAP_SYS_NICE" in lines[0] and "or use 0" in lines[0]
        assert "serving" not in p.stderr
    assert not out.exists()


@needs_fifo
def test_check_realtime_config_passes_a_priority_the_process_may_have():
    check_realtime_config(load_config(preset="impedance", overrides=["realtime.priority=99"]))
    assert os.sched_getscheduler(0) != os.SCHED_FIFO  # tried and undone

"""Command line: ``rehab-ilc simulate [CONFIG.toml] [--preset NAME] [--set key=value ...] --out DIR``."""

from __future__ import annotations

import contextlib
import json
import math
import warnings
from pathlib import Path
from typing import Any, NoReturn

import typer

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    help="Iterative learning and adaptive iterative-learning control of a 2-DOF rehabilitation arm.",
)


def _version(value: bool) -> None:
    if value:
        from importlib.metadata import PackageNotFoundError, version

        from . import __version__

        try:
            installed = version("rehab_ilc")
        except PackageNotFoundError:  # run from a source tree that was not installed
            installed = __version__
        typer.echo(f"rehab-ilc {installed}")
        raise typer.Exit()


@app.callback()
def _main(
    _version_flag: bool = typer.Option(
        False, "--version", callback=_version, is_eager=True, help="Print the version and exit."
    ),
) -> None:
    """Iterative learning and adaptive iterative-learning control of a 2-DOF rehabilitation arm."""


def _console(stderr: bool = False):
    """The console a command prints to. On a terminal, lines wrap at its width; piped or redirected
    (a log, ``| tee``), nothing wraps: a path or a number is never split across lines."""
    from rich.console import Console

    console = Console(stderr=stderr, soft_wrap=True)
    if not console.is_terminal:  # rich would assume 80 columns
        console = Console(stderr=stderr, soft_wrap=True, width=max(console.width, 240))
    return console


class _Interrupted(BaseException):
    """SIGINT or SIGTERM, raised in the main thread by :func:`_stop_on_signals`' handler: a
    ``BaseException``, as ``KeyboardInterrupt`` is, so no ``except Exception`` swallows it."""

    def __init__(self, signum: int):
        import signal

        super().__init__(signum)
        self.signum, self.name = signum, signal.Signals(signum).name


@contextlib.contextmanager
def _stop_on_signals(raise_now=lambda: True):
    """While the block runs, SIGINT (Ctrl-C) and SIGTERM end it: the first raises
    :class:`_Interrupted` in the main thread when ``raise_now()`` says so (otherwise it is only
    recorded, in the list this yields, for the block to stop at its next step), a second one
    always raises. Afterwards both are ignored until the command has said what it kept."""
    from .realtime.operator import stop_signals

    def on_signal(signum, caught):
        if len(caught) > 1 or raise_now():
            raise _Interrupted(signum)

    with stop_signals(on_signal) as caught:
        yield caught


def _end_on_signal(message: str, signum: int) -> NoReturn:
    """A command's last line after SIGINT or SIGTERM ended it: what was kept; exit 128 + the signal."""
    typer.secho(message, fg=typer.colors.YELLOW, err=True)
    raise typer.Exit(128 + signum)


def signal_name(signum: int) -> str:
    import signal

    return signal.Signals(signum).name


def _fail(msg: str, code: int = 2):
    typer.secho(f"error: {msg}", fg=typer.colors.RED, err=True)
    raise typer.Exit(code)


def _table(iterations, console):
    """The per-trial table: the tracking errors, and, with a patient, what the impedance law is
    judged by (the residual of eq. 4) and the contact force."""
    from rich.table import Table

    patient = bool(iterations) and "rms_impedance_residual" in iterations[0]
    title = "per-trial errors (true, deg)" + ("; impedance residual (N m) and contact force (N)" if patient else "")
    table = Table(title=title)
    cols = ["k", "RMS e1", "RMS e2", "max e1", "max e2", "RMS e1'", "RMS e2'"]
    cols += ["resid 1", "resid 2", "max |F|"] if patient else ["W_k"]
    for col in cols:
        table.add_column(col, justify="right")
    for it in iterations:
        d = [math.degrees(v) for v in (*it["rms_error"], *it["max_error"], *it["rms_velocity_error"])]
        row = [str(it["k"]), *(f"{v:.4f}" for v in d)]
        if patient:
            row += [*(f"{v:.3f}" for v in it["rms_impedance_residual"]), f"{it['max_contact_force_norm']:.1f}"]
        else:
            row.append(f"{it['energy']:.4g}")
        table.add_row(*row)
    console.print(table)


def _presets() -> str:
    from .io.config import available_presets

    return ", ".join(available_presets())


def _laws() -> str:
    from .control.registry import LAWS

    return ", ".join(LAWS)


def _sections() -> str:
    from .io.config_reference import sections

    return ", ".join(name for name, _ in sections())


# the allowed values in the help texts come from what validates them: the presets on disk, the
# law registry, the configuration models
_PRESET_HELP = f"Start from a preset: {_presets()}."
_CONFIG_HELP = f"TOML config; sections {_sections()}."
_LAWS_HELP = f"Comma-separated controller kinds: {_laws()}."
_UNSET_HELP = "Put one key back to its default (an optional feature: off): --unset controller.q_filter_cutoff"
_OVERWRITE_HELP = "Replace a non-empty OUT that rehab-ilc wrote, whole, once the new result is complete."


@app.command()
def simulate(
    config: Path | None = typer.Argument(None, help=_CONFIG_HELP),
    preset: str | None = typer.Option(None, "--preset", "-p", help=_PRESET_HELP),
    set_: list[str] = typer.Option(
        [], "--set", "-s", help="Override one key, value in TOML: --set arm.masses=[1.6,1.2]"
    ),
    unset: list[str] = typer.Option([], "--unset", help=_UNSET_HELP),
    out: Path = typer.Option(..., "--out", "-o", help="Output directory: new or empty (or --overwrite)."),
    overwrite: bool = typer.Option(False, "--overwrite", help=_OVERWRITE_HELP),
    figures: bool = typer.Option(True, "--figures/--no-figures", help="Write PNG figures."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No table, no progress."),
):
    """Run a session of trials and write config.toml, results.nc, summary.json and figures to OUT.

    OUT appears complete or not at all: everything is written into a temporary sibling and
    renamed into place at the end (a diverged run too)."""

    from .io.config import ConfigError, load_config
    from .io.outdir import OutputDirError, check_output_dir
    from .io.results import write_outputs

    console = _console()
    try:
        cfg = load_config(config, preset, set_, unset=unset)
        check_output_dir(out, overwrite)
    except (ConfigError, OutputDirError) as err:
        _fail(str(err))
    # Ctrl-C or SIGTERM: the session ends after the trial that is running, and the trials
    # completed are written as an interrupted session; before the first trial (while the kernels
    # compile) nothing is written
    started: list[int] = []
    try:
        with warnings.catch_warnings(record=True) as warned, _stop_on_signals(lambda: not started) as caught:
            warnings.simplefilter("always", RuntimeWarning)
            result = _run_session(cfg, quiet, console, started, stop=lambda: bool(caught))
    except _Interrupted as stop:
        typer.secho(f"interrupted ({stop.name}) before the first trial ended: nothing written", fg="yellow", err=True)
        raise typer.Exit(128 + stop.signum) from None
    for w in warned:
        typer.secho(f"warning: {w.message}", fg=typer.colors.YELLOW, err=True)
    if caught:
        name = signal_name(caught[0])
        result.interrupted = f"{name}: stopped after trial {len(result.iterations)} of {cfg.simulation.iterations}"
    _write_atomically(out, overwrite, lambda tmp: write_outputs(result, tmp, figures=figures))
    if not quiet:
        _table(result.iterations, console)
    if caught:
        _end_on_signal(
            f"interrupted ({name}) after trial {len(result.iterations)} of {cfg.simulation.iterations}: the completed "
            f"trials are written to {out} (summary.json: interrupted); a session does not resume, rerun it whole",
            caught[0],
        )
    if result.diverged:
        d = result.diverged_at
        typer.secho(
            f"diverged in trial {d['trial']} at t = {d['time']:.4f} s, joint {d['joint']}: {d['reason']}; "
            f"{len(result.iterations)} completed trial(s) saved in {out}",
            fg=typer.colors.YELLOW,
            err=True,
        )
        raise typer.Exit(3)
    if not quiet:
        console.print(f"wrote {out}/config.toml, results.nc, summary.json" + (" and figures" if figures else ""))


def _write_atomically(out: Path, overwrite: bool, write) -> None:
    """``write(tmp)`` into a temporary sibling of OUT, renamed into place when complete
    (:func:`rehab_ilc.io.outdir.atomic_output_dir`); a failure is one line naming --out."""
    from .io.outdir import OutputDirError, atomic_output_dir

    try:
        with atomic_output_dir(out, overwrite) as tmp:
            write(tmp)
    except OutputDirError as err:
        _fail(str(err))
    except OSError as err:  # a full disk, a directory removed meanwhile: OUT is as it was
        _fail(f"--out: could not write {out} ({err.strerror or err}); it was left as it was", 1)


COMPILE_NOTICE = (
    "compiling the kernels: the first run after installing or changing rehab_ilc, about a minute on two cores; "
    "later runs load them from numba's cache"
)


def _compile_notice(quiet: bool) -> str:
    """Say, before a first run, that the kernels are being compiled (a run is otherwise silent
    for its first minute): a line on stderr, where a pipe or a log sees it too, and the text
    for a progress bar's status. Nothing when they are cached, or with --quiet."""
    from .numerics.jit import is_cached
    from .simulation.kernel import session_trials

    if quiet or is_cached(session_trials):
        return ""
    typer.secho(COMPILE_NOTICE, fg=typer.colors.CYAN, err=True)
    return "compiling the kernels (first run only)"


def _run_session(cfg, quiet, console, started: list[int], stop=None):
    """The session, with a progress bar unless quiet; refusals become a clean exit 2.
    ``started`` receives each trial's number as it ends; ``stop`` as for ``simulate``."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from .control.stability import StabilityError
    from .io.config import ConfigError
    from .simulation.session import simulate as run_session

    if cfg.imu.enabled:  # fused in Python at every sample: the loop against the simulated arm
        from .realtime.loop import simulate_loop as run_session
    compiling = _compile_notice(quiet)
    n = cfg.simulation.iterations

    def status(metrics):
        return "diverged" if metrics is None else f"RMS e1 {math.degrees(metrics['rms_error'][0]):.4f} deg"

    try:
        if quiet:
            result = run_session(cfg, lambda k, _metrics: started.append(k), stop)
        elif not console.is_terminal:  # a pipe or a log: a line on stderr every tenth of the session
            every = max(1, n // 10)

            def lines(k, metrics):
                started.append(k)
                if k == 1 or k % every == 0 or k == n or metrics is None:
                    typer.echo(f"trial {k}/{n}: {status(metrics)}", err=True)

            result = run_session(cfg, lines, stop)
        else:
            with Progress(
                TextColumn("[bold]trials"),
                BarColumn(),
                MofNCompleteColumn(),
                TimeElapsedColumn(),
                TextColumn("{task.fields[status]}"),
                console=console,
                transient=True,
            ) as prog:
                task = prog.add_task("trials", total=n, status=compiling)

                def progress(k, metrics):
                    started.append(k)
                    prog.update(task, completed=k, status=status(metrics))

                result = run_session(cfg, progress, stop)
    except (StabilityError, ConfigError) as err:
        _fail(str(err))
    return result


@app.command()
def ablation(
    out: Path = typer.Option(..., "--out", "-o", help="Output directory: new or empty (or --overwrite)."),
    overwrite: bool = typer.Option(False, "--overwrite", help=_OVERWRITE_HELP),
    iterations: int = typer.Option(200, "--iterations", "-n", min=1, help="Trials per variant."),
):
    """Faithful eq. 5 vs each robust variant switched off in turn: ablation.json, .md and .png in OUT."""

    from .io.config import ConfigError
    from .io.outdir import OutputDirError, check_output_dir
    from .studies import ABLATION_VARIANTS, write_ablation
    from .studies import ablation as run_ablation

    try:
        check_output_dir(out, overwrite)
    except OutputDirError as err:
        _fail(str(err))
    console = _console()
    with console.status("running variants") as status:
        done = []

        def progress(label):
            done.append(label)
            status.update(f"{len(done)}/{len(ABLATION_VARIANTS)} variants done ({label})")

        try:
            rows = run_ablation(iterations, progress)
        except ConfigError as err:
            _fail(str(err))
    _write_atomically(out, overwrite, lambda tmp: write_ablation(rows, tmp))
    typer.echo((out / "ablation.md").read_text())


@app.command()
def compare(
    config: Path | None = typer.Argument(None, help="TOML config of the scenario."),
    preset: str | None = typer.Option(None, "--preset", "-p", help=_PRESET_HELP),
    controllers: str = typer.Option("pd,pid_ilc,ailc,combined", "--controllers", "-c", help=_LAWS_HELP),
    set_: list[str] = typer.Option([], "--set", "-s", help="Override one key (TOML value)."),
    unset: list[str] = typer.Option([], "--unset", help=_UNSET_HELP),
    out: Path = typer.Option(..., "--out", "-o", help="Output directory: new or empty (or --overwrite)."),
    overwrite: bool = typer.Option(False, "--overwrite", help=_OVERWRITE_HELP),
):
    """The same scenario under several controllers: compare.json, compare.md and compare.png in OUT."""

    from .control.registry import LAWS as KIND_CODES
    from .control.stability import StabilityError
    from .io.config import ConfigError
    from .io.outdir import OutputDirError, check_output_dir
    from .studies import compare as run_compare
    from .studies import write_compare

    kinds = [k.strip() for k in controllers.split(",") if k.strip()]
    unknown = [k for k in kinds if k not in KIND_CODES]
    if unknown or not kinds:
        _fail(f"--controllers: unknown {', '.join(unknown) or '(none given)'}; choose from {', '.join(KIND_CODES)}")
    repeated = sorted({k for k in kinds if kinds.count(k) > 1})
    if repeated:  # each would run the same sessions again (a long list would run for hours)
        times = ", ".join(f"{k} {kinds.count(k)} times" for k in repeated)
        _fail(f"--controllers: each kind at most once, got {times}")
    try:
        check_output_dir(out, overwrite)
    except OutputDirError as err:
        _fail(str(err))
    console = _console()
    try:
        with console.status("running controllers") as status, warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            rows = run_compare(preset, kinds, config, set_, lambda k: status.update(f"{k} done"), unset=unset)
    except (ConfigError, StabilityError) as err:
        _fail(str(err))
    title = f"{preset or config}: " + " vs ".join(kinds)
    _write_atomically(out, overwrite, lambda tmp: write_compare(rows, tmp, title))
    typer.echo((out / "compare.md").read_text())


@app.command()
def sensors(
    config: Path | None = typer.Argument(None, help="TOML config of the scenario."),
    preset: str | None = typer.Option(None, "--preset", "-p", help=_PRESET_HELP),
    set_: list[str] = typer.Option([], "--set", "-s", help="Override one key (TOML value)."),
    unset: list[str] = typer.Option([], "--unset", help=_UNSET_HELP),
    out: Path = typer.Option(..., "--out", "-o", help="Output directory: new or empty (or --overwrite)."),
    overwrite: bool = typer.Option(False, "--overwrite", help=_OVERWRITE_HELP),
):
    """The scenario with its encoders, then with an IMU on each link ([imu]): what IMU angles
    cost the learning. sensors.json, sensors.md and sensors.png in OUT."""

    from .control.stability import StabilityError
    from .io.config import ConfigError, load_config
    from .io.outdir import OutputDirError, check_output_dir
    from .studies import compare_sensors, write_sensors

    try:
        cfg = load_config(config, preset, set_, unset=unset)
        check_output_dir(out, overwrite)
    except (ConfigError, OutputDirError) as err:
        _fail(str(err))
    console = _console()
    try:
        with console.status("encoders, then IMUs") as status, warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            rows = compare_sensors(cfg, lambda label: status.update(f"{label} done"))
    except (ConfigError, StabilityError) as err:
        _fail(str(err))
    title = f"{preset or config}: encoders vs IMUs"
    _write_atomically(out, overwrite, lambda tmp: write_sensors(rows, tmp, title))
    typer.echo((out / "sensors.md").read_text())


@app.command()
def bench(
    as_json: bool = typer.Option(False, "--json", help="Print the figures as JSON."),
    quick: bool = typer.Option(False, "--quick", help="Fewer repetitions and a 100-session batch."),
):
    """Benchmarks against MuJoCo and python-control on the paper's arm (needs the bench extras)."""
    try:
        import control  # noqa: F401
        import mujoco  # noqa: F401
    except ImportError as err:
        _fail(f'rehab-ilc bench needs the bench extras ({err}): in the repository\'s checkout, pip install ".[bench]"')
    from .bench import main as run_bench

    run_bench(as_json, quick)


_SCHEDULER_HELP = (
    "A Dask scheduler's address (tcp://HOST:PORT: dask scheduler / dask worker, dask-jobqueue, "
    "dask-kubernetes); default: a LocalCluster on this machine."
)
_WORKERS_HELP = "The LocalCluster's worker processes (default: one per core)."


class _CheckProgress:
    """Members validated so far, with an ETA, while a large population is checked before the
    work starts (a population of 100 000 takes about a minute)."""

    SHOWN_FROM = 5000  # members: below, the check is over before a bar would help

    def __init__(self, console, quiet: bool):
        self.console, self.quiet = console, quiet
        self.bar: Any = None

    def __call__(self, done: int, total: int) -> None:
        if self.quiet or total < self.SHOWN_FROM:
            return
        if self.bar is None:
            from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

            self.bar = Progress(
                TextColumn("checking members"),
                BarColumn(),
                MofNCompleteColumn(),
                TextColumn("ETA"),
                TimeRemainingColumn(),
                console=self.console,
                transient=True,
            )
            self.bar.start()
            self.task = self.bar.add_task("check", total=total)
        self.bar.update(self.task, completed=done)

    def stop(self) -> None:
        if self.bar is not None:
            self.bar.stop()
            self.bar = None


class _StudyProgress:
    """Members done, rate and ETA on the terminal, and the Dask dashboard's address."""

    def __init__(self, console, quiet: bool):
        self.console, self.quiet = console, quiet
        self.bar: Any = None  # a rich Progress once started
        self.task: Any = None

    def start(self, total: int, done: int, dashboard: str | None, workers: int) -> None:
        if self.quiet:
            return
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            TaskProgressColumn,
            TextColumn,
            TimeElapsedColumn,
            TimeRemainingColumn,
        )

        if done:
            self.console.print(f"resuming: {done} of {total} members already in the store")
        self.console.print(f"{workers} Dask worker(s)" + (f"; dashboard: {dashboard}" if dashboard else ""))
        self.bar = Progress(
            TextColumn("members"),
            BarColumn(),
            MofNCompleteColumn(),
            TaskProgressColumn(),
            TextColumn("{task.fields[rate]}"),
            TimeElapsedColumn(),
            TextColumn("ETA"),
            TimeRemainingColumn(),
            console=self.console,
        )
        self.bar.start()
        self.task = self.bar.add_task("members", total=total, completed=done, rate="")
        import time

        self._t0, self._done0 = time.perf_counter(), done

    def checked(self, members: int, refused: int, first: str | None) -> None:
        if self.quiet:
            return
        if refused:
            shown = first if first is None or len(first) <= 160 else first[:157] + "..."
            self.console.print(f"stability check: {refused} of {members} members refused, not run (first: {shown})")
        else:
            self.console.print(f"stability check: all {members} members pass")

    def damaged(self, lines: list[str]) -> None:
        # shown even with --quiet: the store did not hold what it said it did
        for line in lines:
            self.console.print(f"store: {line}", markup=False, highlight=False)

    def advance(self, members: int) -> None:
        if self.bar is None:
            return
        import time

        self.bar.advance(self.task, members)
        done = self.bar.tasks[0].completed - self._done0
        self.bar.update(self.task, rate=f"{done / max(time.perf_counter() - self._t0, 1e-9):.1f} members/s")

    def stop(self) -> None:
        if self.bar is not None:
            self.bar.stop()


@app.command()
def study(
    study_file: Path = typer.Argument(..., metavar="STUDY.toml", help="The study: base, population, grid, seeds."),
    out: Path = typer.Option(..., "--out", "-o", help="The run store: new or empty, or this study's (resumed)."),
    scheduler: str | None = typer.Option(None, "--scheduler", help=_SCHEDULER_HELP),
    workers: int | None = typer.Option(None, "--workers", "-w", min=1, help=_WORKERS_HELP),
    report: bool = typer.Option(True, "--report/--no-report", help="Write OUT/report.html at the end."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress."),
):
    """Run a study on Dask: OUT/results.zarr (per member and trial every metric), OUT/study.toml and
    OUT/report.html. Rerunning it on the same OUT resumes: finished chunks are not run again."""

    from .studies.run import load_study, run_study
    from .studies.spec import StudyError

    _check_store_dir(out, "study")
    console = _console()
    checking = _CheckProgress(console, quiet)
    try:
        prepared = load_study(study_file, progress=checking)
    except StudyError as err:
        _fail(str(err))
    finally:
        checking.stop()
    shown = _StudyProgress(console, quiet)
    try:
        with _stop_on_signals():
            outcome = run_study(prepared, out, scheduler, workers, progress=shown)
    except _Interrupted as stop:
        shown.stop()
        _study_interrupted(stop, prepared, study_file, out)
    except StudyError as err:
        _fail(str(err))
    except OSError as err:
        _store_write_failed(out, err)
    finally:
        shown.stop()
    if report:
        from .studies.report import write_report

        try:
            write_report(out)
        except OSError as err:
            _store_write_failed(out, err)
    if not quiet:
        console.print(
            f"{outcome.members} members in {outcome.chunks} chunks: {outcome.chunks_run} run, "
            f"{outcome.chunks_skipped} already done; {outcome.seconds:.1f} s; wrote {out}/results.zarr"
            + (" and report.html" if report else "")
        )


def _study_interrupted(stop: _Interrupted, prepared, study_file: Path, out: Path) -> None:
    """The one line a study's end on a signal prints: what the store kept, and how to resume."""
    from .studies.store import RunStore

    store = RunStore(out, prepared.plan.size, prepared.spec.chunk)
    done = len(store.done())
    _end_on_signal(
        f"interrupted ({stop.name}): {done} of {store.n_chunks} chunks kept in {out}/results.zarr; "
        f"resume with: rehab-ilc study {study_file} --out {out}",
        stop.signum,
    )


@app.command()
def tune(
    tune_file: Path = typer.Argument(..., metavar="TUNE.toml", help="The search: base, population, search, objective."),
    out: Path = typer.Option(..., "--out", "-o", help="New or empty, or this tuning's (resumed)."),
    scheduler: str | None = typer.Option(None, "--scheduler", help=_SCHEDULER_HELP),
    workers: int | None = typer.Option(None, "--workers", "-w", min=1, help=_WORKERS_HELP),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress."),
):
    """Tune gains with Optuna over a population: OUT/best.toml (a config rehab-ilc simulate runs),
    OUT/tune.json, OUT/optuna.sqlite3 (resumable) and OUT/report.html with the held-out validation."""

    from .studies.report import write_report
    from .studies.spec import StudyError
    from .studies.tune import load_tune
    from .studies.tune import tune as run_tune

    _check_store_dir(out, "tuning")
    console = _console()
    checking = _CheckProgress(console, quiet)
    try:
        prepared = load_tune(tune_file, progress=checking)
    except StudyError as err:
        _fail(str(err))
    finally:
        checking.stop()

    from .simulation.datasets import METRIC_UNITS
    from .studies.report import unit_scale

    # the objective as the report shows it: radians in degrees, with its unit
    scale, unit = unit_scale(METRIC_UNITS.get(prepared.metric))
    shown = lambda v: f"{v * scale:.4g}" + (f" {unit}" if unit else "")  # noqa: E731

    def progress(done, total, best):
        if not quiet:
            console.print(f"trial {done}/{total}: best {shown(best)}" if best is not None else f"trial {done}/{total}")

    try:
        with _stop_on_signals():
            outcome = run_tune(prepared, out, scheduler, workers, progress=progress)
        write_report(out)
    except _Interrupted as stop:
        _tune_interrupted(stop, prepared, tune_file, out)
    except StudyError as err:
        _fail(str(err))
    except OSError as err:
        _store_write_failed(out, err)
    v = outcome.validation
    console.print(
        f"best: trial {outcome.best_trial}, {prepared.spec.objective.statistic} {prepared.metric} at session "
        f"trial {prepared.trial} = {shown(outcome.best_value)}"
        + (f" (base gains {shown(outcome.base_value)})" if outcome.base_value is not None else "")
        + f"; held out ({v['size']} members): tuned {shown(v['tuned'])}, base {shown(v['base'])}, "
        f"{v['ratio']:.3g}x lower; wrote {out}/best.toml, tune.json and report.html"
    )


def _tune_interrupted(stop: _Interrupted, prepared, tune_file: Path, out: Path) -> None:
    """The one line a tuning's end on a signal prints: the trials its storage kept, and how to resume."""
    from .studies.tune import trials_done

    done = trials_done(out)
    _end_on_signal(
        f"interrupted ({stop.name}): {done} of {prepared.spec.budget.trials} trials kept in {out}; the ones "
        f"running are run again on resuming, with: rehab-ilc tune {tune_file} --out {out}",
        stop.signum,
    )


@app.command("report")
def report_cmd(out: Path = typer.Argument(..., metavar="DIR", help="A study's or a tuning's --out directory.")):
    """Rebuild DIR/report.html from what DIR holds."""
    from .studies.report import write_report
    from .studies.spec import StudyError

    try:
        path = write_report(out)
    except StudyError as err:
        _fail(str(err))
    except OSError as err:
        _store_write_failed(out, err, "DIR")
    typer.echo(f"wrote {path}")


def _check_store_dir(out: Path, what: str) -> None:
    """A study's or a tuning's --out, checked before any work (loading a large study takes a
    while): an existing directory this user can write, or a path it can create. Links and
    what the directory holds are the store's to check."""
    import os

    if out.is_symlink():
        return
    if out.exists():
        if not out.is_dir():
            _fail(f"--out: {out} is a file, not a directory: give a new or empty directory, or this {what}'s to resume")
        if not os.access(out, os.W_OK | os.X_OK):
            _fail(f"--out: {out} is not writable for this user: give a directory it can write")
        return
    ancestor = out.absolute().parent
    while not ancestor.exists() and ancestor != ancestor.parent:
        ancestor = ancestor.parent
    if not ancestor.is_dir():
        _fail(f"--out: cannot create {out}: {ancestor} is a file, not a directory")
    if not os.access(ancestor, os.W_OK | os.X_OK):
        _fail(f"--out: cannot create {out}: {ancestor} is not writable for this user")


def _store_write_failed(out: Path, err: OSError, option: str = "--out") -> None:
    """A file of a study's or tuning's directory that could not be written (a full disk, a
    directory made read-only meanwhile): one line naming it; what is done stays done."""
    if not err.filename:
        raise err  # not the directory's (a cluster that cannot start, say): not ours to word
    _fail(
        f"{option}: could not write {err.filename} in {out} ({err.strerror or err}); "
        "what was finished before is kept, rerun to resume",
        1,
    )


@app.command("presets")
def list_presets():
    """List the built-in presets."""
    from .io.config import available_presets

    for name in available_presets():
        typer.echo(name)


rig_app = typer.Typer(
    no_args_is_help=True, help="The real-time loop against a rig: serve, run, stop, reset, shutdown, recover."
)
app.add_typer(rig_app, name="rig")

_RIG_URL = "udp://127.0.0.1:47800"
_ARM_URL_HELP = (
    "Where the arm is: udp://127.0.0.1:PORT (the rig), daq://127.0.0.1:PORT (an NI gRPC device server, "
    "e.g. `rig serve --as daq`), daq://local (this machine's NI-DAQmx driver) or canopen://INTERFACE/CHANNEL "
    "(CiA 402 drives through python-can; canopen://virtual/NAME: the CANopen twin in this process)."
)


def _rig_config(config, preset, set_, unset=()):
    from .io.config import ConfigError, load_config
    from .realtime.loop import RealtimeError, check_realtime_config

    try:
        cfg = load_config(config, preset, set_, unset=list(unset))
        check_realtime_config(cfg)
    except (ConfigError, RealtimeError) as err:
        _fail(str(err))
    return cfg


_KEY_HELP = (
    "The rig's key file (default: $REHAB_ILC_RIG_KEY_FILE, else the file `rig serve` created for the port "
    "in the user's runtime directory)."
)


@rig_app.command("serve")
def rig_serve(
    config: Path | None = typer.Argument(
        None, help="TOML config of the plant (arm, patient, actuator, noise, rig limits)."
    ),
    preset: str | None = typer.Option(None, "--preset", "-p", help=_PRESET_HELP),
    set_: list[str] = typer.Option([], "--set", "-s", help="Override one key (TOML value)."),
    unset: list[str] = typer.Option([], "--unset", help=_UNSET_HELP),
    port: int = typer.Option(
        47800, "--port", help="UDP port on 127.0.0.1 (0: any free port, printed); sessions use PORT + 1."
    ),
    duration: float | None = typer.Option(None, "--duration", help="Serve this many seconds (> 0, finite), then exit."),
    key_file: Path | None = typer.Option(
        None,
        "--key-file",
        help="Use this key file (created mode 0600 if missing) instead of a new key in the runtime directory.",
    ),
    as_: str = typer.Option(
        "udp",
        "--as",
        help="udp: the project's rig; daq: the arm on a simulated NI PCI-6289 behind NI's gRPC device-server "
        "protocol (TCP PORT, the [device.daq] channel map).",
    ),
    clock: str = typer.Option(
        "stepped",
        "--clock",
        help="--as daq: the card's sample clock. stepped: a sample per read (the arm's time is the card's, "
        "whatever the calls cost); wall: at the control rate on the wall clock, as a real card.",
    ),
):
    """Run the simulated rig in real time on 127.0.0.1:PORT until Ctrl-C, SIGTERM or `rig shutdown`.

    With --as daq: the DAQ twin (the arm on a simulated NI PCI-6289, NI's gRPC protocol on TCP
    PORT) until Ctrl-C, SIGTERM or --duration."""
    from .realtime.link import KeyFileError
    from .realtime.rig import RigServer

    if duration is not None and not (math.isfinite(duration) and duration > 0):
        _fail(f"--duration: a number of seconds > 0, got {duration}")
    if as_ not in ("udp", "daq"):
        _fail(f"--as: udp or daq, got {as_!r}")
    if clock not in ("stepped", "wall"):
        _fail(f"--clock: stepped or wall, got {clock!r}")
    if as_ == "daq" and not 0 <= port <= 65535:
        _fail(f"--port: must be in 0..65535, got {port}")
    if as_ == "udp" and not 0 <= port <= 65534:
        _fail(f"--port: must be in 0..65534 (a session uses PORT + 1), got {port}")
    cfg = _rig_config(config, preset, set_, unset)
    if as_ == "daq":
        _serve_daq_twin(cfg, port, duration, clock)
        return
    try:
        rig = RigServer(cfg, port, log=lambda m: typer.echo(m, err=True), key_file=key_file)
    except KeyFileError as err:
        _fail(f"--key-file: {err}")
    except (OSError, ValueError) as err:
        _fail(f"--port: cannot serve on 127.0.0.1:{port}: {err}")
    rig.serve(duration)
    typer.echo(json.dumps(rig.counters()), err=True)


def _serve_daq_twin(cfg, port: int, duration: float | None, clock: str) -> None:
    """``rig serve --as daq``: the DAQ twin (:mod:`rehab_ilc.realtime.daq_twin`) until Ctrl-C,
    SIGTERM or ``--duration``."""
    from .io.config import ConfigError, with_device
    from .realtime.operator import stop_signals

    try:  # the card wired as [device.daq] says, or as its defaults (docs/daq.md)
        cfg = with_device(cfg, "daq")
    except ConfigError as err:
        _fail(str(err))
    try:
        from .realtime.daq_twin import DaqTwin

        twin = DaqTwin(cfg, port, log=lambda m: typer.echo(m, err=True), pacing=clock)
    except ImportError as err:
        _fail(str(err))
    except (OSError, RuntimeError) as err:
        _fail(f"--port: cannot serve on 127.0.0.1:{port}: {err}")
    # the card's clock thread and the gRPC server's threads share this process's GIL: hand it
    # over within 0.2 ms, not the interpreter's 5 ms, or every call waits for the clock's tick
    import sys

    sys.setswitchinterval(2e-4)
    with stop_signals(lambda signum, caught: None) as stopped:
        twin.serve(duration, stop=lambda: bool(stopped))


@rig_app.command("run")
def rig_run(
    config: Path | None = typer.Argument(None, help="TOML config of the session."),
    preset: str | None = typer.Option(None, "--preset", "-p", help=_PRESET_HELP),
    set_: list[str] = typer.Option([], "--set", "-s", help="Override one key (TOML value)."),
    unset: list[str] = typer.Option([], "--unset", help=_UNSET_HELP),
    rig: str = typer.Option(_RIG_URL, "--rig", help=_ARM_URL_HELP),
    out: Path = typer.Option(..., "--out", "-o", help="New or empty output directory (recorded as the session goes)."),
    key_file: Path | None = typer.Option(None, "--key-file", help=_KEY_HELP),
    figures: bool = typer.Option(True, "--figures/--no-figures", help="Write PNG figures at the end."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress display."),
):
    """A session of trials in real time against the rig: summary.json, results.nc, cycles.bin, events.jsonl in OUT.

    Ctrl-C or SIGTERM: the supervisor vents the arm in the next cycle, the completed trials are
    written (summary marked interrupted), and the command exits 128 + the signal's number."""
    import shutil
    import signal

    from .io.config import ConfigError
    from .io.results import config_toml, write_outputs
    from .realtime.backends import open_device, parse_url
    from .realtime.device import DeviceError
    from .realtime.link import KeyFileError
    from .realtime.loop import RealtimeSession
    from .realtime.operator import estop_on_signals, preflight_verdict

    try:
        parse_url(rig)
    except ValueError as err:
        _fail(str(err))
    cfg = _rig_config(config, preset, set_, unset)
    try:
        device = open_device(rig, cfg, key_file=key_file)
    except KeyFileError as err:
        _fail(f"--key-file: {err}")
    except DeviceError as err:
        _fail(str(err))
    cfg = getattr(device, "cfg", cfg)  # with the wiring it runs on (its section's defaults where the config had none)
    created = _check_recording_dir(out)
    console = _console(stderr=True)

    def progress(k, metrics):
        if not quiet and metrics is not None:
            skipped = session.skipped_samples[-1] if session.skipped_samples else 0
            console.print(_rig_trial_line(k, cfg.simulation.iterations, metrics, skipped))

    def preflight(figures):
        verdict = preflight_verdict(figures, cfg)
        if verdict.warning is not None:
            typer.secho(verdict.warning, fg=typer.colors.YELLOW, err=True)
        elif not quiet:
            console.print(verdict.line)

    try:
        session = RealtimeSession(cfg, device, out_dir=out, progress=progress, on_preflight=preflight)
    except (ImportError, ConfigError) as err:  # realtime.lsl without pylsl; a session beyond the memory budget
        if created:
            shutil.rmtree(out, ignore_errors=True)
        _fail(str(err))
    (out / "config.toml").write_text(config_toml(cfg))
    try:
        with estop_on_signals(session.supervisor) as caught:  # Ctrl-C, SIGTERM: the arm vented
            result = session.run()
    except DeviceError as err:
        if session.recorder is not None:
            session.recorder.close()
        if created:  # nothing was recorded: leave no empty directory behind
            shutil.rmtree(out, ignore_errors=True)
        _fail(str(err))
    if caught:
        result.interrupted = f"{signal.Signals(caught[0]).name}: the arm was vented and the session ended"
    write_outputs(result, out, figures=figures and bool(result.trials))
    rt = result.realtime
    if "compute_us" in rt:
        console.print(_timing_line(rt))
    done = f"{len(result.iterations)} completed trial(s) saved in {out}"
    if caught:
        _end_on_signal(f"interrupted ({signal.Signals(caught[0]).name}): the arm was vented; {done}", caught[0])
    if rt["supervisor"] != "running":
        typer.secho(f"stopped: {rt['stop_reason']}; {done}", fg=typer.colors.YELLOW, err=True)
        raise typer.Exit(4)
    console.print(f"wrote {out}/summary.json, results.nc, cycles.bin, events.jsonl, trials/")


def _rig_trial_line(k: int, of: int, metrics: dict, skipped: int) -> str:
    """Trial ``k`` of ``of`` on the rig in one line: its RMS errors (deg), the impedance
    residual (N m) with a patient, and the samples a pause of the controller skipped."""
    e = [math.degrees(v) for v in metrics["rms_error"]]
    line = f"trial {k}/{of}: RMS error {e[0]:.3f} / {e[1]:.3f} deg"
    if "rms_impedance_residual" in metrics:
        line += " , impedance residual {:.3f} / {:.3f} N m".format(*metrics["rms_impedance_residual"])
    if skipped:
        line += f" ({skipped} samples skipped)"
    return line


def _timing_line(rt: dict) -> str:
    """A real-time session's timing in one line, from its ``realtime`` record."""
    c, j = rt["compute_us"], rt["jitter_us"]
    return (
        f"cycles {rt['cycles']}: compute p50 {c['p50']:.1f} us, p99 {c['p99']:.1f} us, max {c['max']:.1f} us; "
        f"jitter p99 {j['p99']:.1f} us; missed deadlines {rt['missed_deadlines']} "
        f"({100 * rt['missed_fraction']:.3f} %); trial samples skipped {rt['skipped_samples']}"
    )


def _check_recording_dir(out: Path) -> bool:
    """A recording goes into a new or empty directory (never appended to another) that this user
    can write: checked, and created, before the session starts. Returns whether it is new."""
    from .io.outdir import OutputDirError, check_output_dir, mark_output_dir

    try:
        check_output_dir(out, can_overwrite=False)
    except OutputDirError as err:
        _fail(f"{err}: a recording is never appended to another")
    created = not out.exists()
    try:
        mark_output_dir(out, "recording")
    except OSError as err:
        _fail(f"--out: cannot create {out}: {err.strerror or err}")
    return created


def _device_call(fn, *args, **kw):
    from .realtime.device import DeviceError

    try:
        return fn(*args, **kw)
    except (ValueError, DeviceError) as err:
        _fail(str(err), 1 if isinstance(err, DeviceError) else 2)


@rig_app.command("stop")
def rig_stop(
    rig: str = typer.Option(_RIG_URL, "--rig", help="udp://127.0.0.1:PORT"),
    timeout: float = typer.Option(
        1.0, "--timeout", min=0.05, max=60.0, help="Seconds to wait for the rig's confirmation."
    ),
):
    """Emergency stop, from any local process (no key needed): the rig vents every muscle and stays
    latched until `rig reset`. Exit 0 only once the rig confirmed it; 1 if no rig answered."""
    from .realtime.device import estop

    _device_call(estop, rig, timeout)
    typer.echo(f"{rig}: e-stop confirmed: every muscle vented, latched until `rehab-ilc rig reset`")


@rig_app.command("reset")
def rig_reset(
    rig: str = typer.Option(_RIG_URL, "--rig", help="udp://127.0.0.1:PORT"),
    key_file: Path | None = typer.Option(None, "--key-file", help=_KEY_HELP),
):
    """Stage 1 of a restart (needs the rig's key): clear the latch; the rig stays vented until a session commands it."""
    from .realtime import packets
    from .realtime.device import admin

    flags = _device_call(admin, rig, packets.C_RESET, key_file)
    if flags & packets.F_LATCHED:
        _fail(f"{rig}: the rig acknowledged the reset but is still latched (flags {flags:#x})", 1)
    typer.echo(
        f"{rig}: reset confirmed: latch cleared, vented; the next `rehab-ilc rig run` homes the arm "
        "before its first trial"
    )


@rig_app.command("shutdown")
def rig_shutdown(
    rig: str = typer.Option(_RIG_URL, "--rig", help="udp://127.0.0.1:PORT"),
    key_file: Path | None = typer.Option(None, "--key-file", help=_KEY_HELP),
):
    """Ask the rig server to vent and exit (needs the rig's key); exit 0 once it confirmed."""
    from .realtime import packets
    from .realtime.device import admin

    _device_call(admin, rig, packets.C_SHUTDOWN, key_file)
    typer.echo(f"{rig}: shutdown confirmed: vented, the rig server stops")


@rig_app.command("recover")
def rig_recover(out: Path = typer.Argument(..., metavar="DIR", help="The --out directory of a run that was killed.")):
    """Rebuild summary.json and results.nc from the trials and events saved as the run went.

    Only adds: refuses a directory that is not a rig recording or whose config.toml does not
    load (exit 2), and leaves a file that already holds as many trials as it was (exit 0)."""
    from .realtime.recording import RecoveryError, recover

    try:
        recovery = recover(out)
    except RecoveryError as err:
        _fail(str(err))
    typer.echo(recovery.message)


therapy_app = typer.Typer(
    no_args_is_help=True,
    help="Therapy sessions: protocols run into a patient record, learning carried from session to session.",
)
app.add_typer(therapy_app, name="therapy")

_DB_HELP = "The patient record: a SQLite file (made if new) or a postgresql://USER@HOST/DB URL."


def _open_record(db: str, create: bool = False):
    """The record at --db; only a command that writes sessions (``create=True``) may make one."""
    from .therapy.record import Record, RecordError, shown_patient_id

    try:
        record = Record(db, create=create)
    except RecordError as err:
        _fail(str(err))
    for s in record.reaped:  # sessions whose process died: marked interrupted on opening
        typer.secho(
            f"session {s['number']} of patient {shown_patient_id(s['patient_id'])} was left running ({s['reason']}): "
            "marked interrupted, everything it recorded kept",
            fg=typer.colors.YELLOW,
            err=True,
        )
    return record


def _patient_id(patient: str) -> None:
    from .therapy.record import check_patient_id

    try:
        check_patient_id(patient)
    except ValueError as err:
        _fail(f"--patient: {str(err).removeprefix('patient ID: ')}")


@therapy_app.command("protocols")
def therapy_protocols():
    """List the shipped protocols, with what each does."""
    from .therapy.protocol import available_protocols, load_protocol

    for name in available_protocols():
        protocol, _ = load_protocol(name)
        typer.echo(f"{name}: {protocol.description}")


@therapy_app.command("run")
def therapy_run(
    protocol: str = typer.Argument(..., metavar="PROTOCOL", help="A protocol file, or a shipped protocol's name."),
    patient: str = typer.Option(..., "--patient", help="The patient's ID."),
    db: str = typer.Option(..., "--db", help=_DB_HELP),
    sessions: int = typer.Option(1, "--sessions", "-n", min=1, max=1000, help="Sessions in a row (one per day)."),
    rig: str | None = typer.Option(
        None,
        "--rig",
        help="Run on the arm at this URL instead of simulating, as `rig run --rig` takes it (udp://, daq://; "
        "the rig runs the protocol's preset).",
    ),
    key_file: Path | None = typer.Option(None, "--key-file", help=_KEY_HELP),
    daily_change: float = typer.Option(
        0.08,
        "--daily-change",
        min=0.0,
        max=0.5,
        help="The simulated patient's stiffness and spasticity fall by this fraction per session.",
    ),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress."),
):
    """Run sessions of PROTOCOL for a patient: each phase, repetition and event goes into the record as it
    happens; the next session starts from what the controller learned (when the calibration allows).

    SIGTERM or Ctrl-C: the session is recorded as interrupted with everything it finished, and the
    command exits 128 + the signal's number. A second run for a patient whose session is running
    is refused."""
    from .control.stability import StabilityError
    from .io.config import ConfigError
    from .simulation.batch import refuse_imu
    from .therapy.protocol import ProtocolError, load_protocol
    from .therapy.record import RecordError
    from .therapy.runner import RigStopped, Terminated, TherapyRunner, protocol_config, terminated_by_signals

    _patient_id(patient)
    try:
        proto, text = load_protocol(protocol)
        cfg = protocol_config(proto)  # its preset and set, checked before anything is opened or moves
        if rig is None:  # the simulated patient's trials are compiled: no IMU angles there
            refuse_imu(cfg)
    except ProtocolError as err:
        _fail(str(err))
    except ConfigError as err:
        _fail(f"PROTOCOL: {err}")
    device, simulated_patient = _therapy_device(rig, key_file, patient, daily_change)
    console = _console()
    record = _open_record(db, create=True)
    if record.read_only:
        record.close()
        _fail(f"--db {record.url}: the record is read-only for this user; a session writes to it (give a writable one)")

    progress = _therapy_progress(console, quiet)

    runner = None
    done = 0
    try:
        with terminated_by_signals(), warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            runner = TherapyRunner(proto, text, record, patient, device, simulated_patient, progress)
            for _ in range(sessions):
                try:
                    outcome = runner.run_session()
                except RigStopped as err:
                    record.close()
                    _fail(f"--rig: {err}; the session is recorded as interrupted with every finished repetition", 4)
                except (ConfigError, StabilityError) as err:  # a phase's settings the config refuses
                    record.close()
                    _fail(f"PROTOCOL: {err}; the session is recorded as interrupted")
                done += 1
                residual = (
                    f"; impedance residual {outcome.first_residual:.3f} -> {outcome.last_residual:.3f} N m"
                    if outcome.first_residual is not None and outcome.last_residual is not None
                    else ""
                )
                console.print(
                    f"session {outcome.number} done: {outcome.repetitions} repetitions, "
                    f"starts {', '.join(outcome.starts)}{residual}"
                )
    except Terminated as stop:
        _interrupted(record, runner, stop, sessions - done)
    except RecordError as err:  # refused (a session running), or the record cannot be written
        record.close()
        _fail(str(err))
    record.close()


def _therapy_device(rig: str | None, key_file: Path | None, patient: str, daily_change: float):
    """``therapy run``'s device and simulated patient: the rig at ``rig`` (no simulated patient:
    the rig simulates its own), else the simulation with the patient's simulated limb."""
    from .therapy.runner import RigBackend, SimulatedPatient, SimulationBackend

    if rig is None:
        return SimulationBackend(), SimulatedPatient.for_patient(patient, rate=daily_change)
    from .realtime.backends import parse_url

    try:
        parse_url(rig)
    except ValueError as err:
        _fail(str(err))
    return RigBackend(rig, key_file=str(key_file) if key_file else None), None


def _therapy_progress(console, quiet: bool):
    """``therapy run``'s progress: a line per phase, calibration and repetition."""

    def progress(event, info):
        if quiet:
            return
        if event == "phase":
            console.print(f"session {info['session']}: {info['name']}")
        elif event == "calibration":
            prom = ", ".join(f"[{lo:.2f}, {hi:.2f}]" for lo, hi in zip(*info["prom"], strict=True))
            k = ", ".join(f"{v:.2f}" for v in info["stiffness"])
            console.print(f"  range of motion (rad) {prom}; passive stiffness {k} N m/rad")
        elif event == "repetition":
            res = info.get("rms_impedance_residual")
            err = info.get("rms_error")
            line = f"  {info['phase']} {info['k']}/{info['of']}"
            if err is not None:
                line += f": RMS error {max(err) * 180 / math.pi:.3f} deg"
            if res is not None:
                line += f", impedance residual {max(res):.3f} N m"
            if info.get("peak_force") is not None:
                line += f", peak force {info['peak_force']:.1f} N"
            console.print(line)

    return progress


def _interrupted(record, runner, stop, left: int) -> None:
    """The one line a signal's end of ``therapy run`` prints, after the session is marked."""
    from .therapy.record import RecordError, shown_patient_id

    name, code = stop.name, 128 + stop.signum
    if runner is None or runner.current is None:
        record.close()
        _fail(f"interrupted ({name}) before a session started: no session recorded", code)
    session_id, number = runner.current
    try:
        # the signal may have come between the session's start and its phases, or as it ended
        record.interrupted(session_id, f"{name}: the process was asked to stop")
    except RecordError:
        pass  # marked already (the usual case), or ended
    try:
        status = next((s["status"] for s in record.sessions(runner.patient_id) if s["id"] == session_id), "?")
        kept = len(record.repetitions(session_id))
        phases = sum(p["ended_at"] is not None for p in record.phases(session_id))
    except RecordError as err:
        record.close()
        _fail(f"interrupted ({name}): session {number} could not be read back: {err}", code)
    record.close()
    again = "the same command again" + (f" with --sessions {left}" if left > 1 else "")
    who = shown_patient_id(runner.patient_id)
    typer.secho(
        f"interrupted ({name}): session {number} of patient {who} is recorded as {status} with its {kept} "
        f"finished repetition(s) and {phases} completed phase(s); to continue, run {again} "
        f"(session {number + 1} starts from what was learned)",
        fg=typer.colors.YELLOW,
        err=True,
    )
    raise typer.Exit(code)


@therapy_app.command("report")
def therapy_report(
    patient: str = typer.Option(..., "--patient", help="The patient's ID."),
    db: str = typer.Option(..., "--db", help=_DB_HELP),
    out: Path = typer.Option(..., "--out", "-o", help="The report: FILE.html (opens offline) or FILE.pdf."),
):
    """A patient's progress across sessions as one HTML page (or a PDF, for --out FILE.pdf): range of
    motion, stiffness, spasticity, smoothness, tracking error, interaction force, repetitions and events."""
    import os

    from .therapy.report import REPORT_SUFFIXES, write_progress_report

    _patient_id(patient)
    where = out.absolute().parent
    if out.is_dir():
        _fail(f"--out {out}: is a directory; give FILE.html or FILE.pdf")
    if out.suffix.lower() not in REPORT_SUFFIXES:
        _fail(f"--out {out}: give FILE.html or FILE.pdf (the report is written as HTML, or as a PDF)")
    if not where.is_dir():
        _fail(f"--out {out}: the directory {where} does not exist")
    if not os.access(where, os.W_OK | os.X_OK):
        _fail(f"--out {out}: this user cannot write in {where} (its permissions)")
    record = _open_record(db)
    try:
        path = write_progress_report(record, patient, out)
    except ValueError as err:
        _fail(f"--patient: {err}")
    except OSError as err:  # the directory changed since the check
        _fail(f"--out {out}: cannot write it ({err.strerror or err})")
    finally:
        record.close()
    typer.echo(f"wrote {path}")


@therapy_app.command("patients")
def therapy_patients(db: str = typer.Option(..., "--db", help=_DB_HELP)):
    """The patients in the record, with their sessions."""
    from .therapy.record import shown_patient_id

    record = _open_record(db)
    for p in record.patients():
        typer.echo(  # an ID that breaks the rules (recorded by an older version) is shown escaped
            f"{shown_patient_id(p['id'])}: {p.get('sessions', 0)} session(s)"
            + (f", last {p['last_session_at']:%Y-%m-%d %H:%M} UTC" if p.get("last_session_at") else "")
        )
    record.close()


def main():  # entry point
    app()


if __name__ == "__main__":
    main()

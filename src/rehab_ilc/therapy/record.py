"""The patient record: patients, therapy sessions, their phases, repetitions and events, and the
learned state carried from one session to the next, in a relational database.

SQLite is the embedded default (a file path); PostgreSQL is reached by URL. The schema is kept by
Alembic migrations shipped inside the package (``rehab_ilc/therapy/migrations``): opening a
:class:`Record` applies ``alembic upgrade head``, so a record written by an older version of the
package is brought up to date, and a new file or an empty database becomes a record.

Every public method of :class:`Record` is one transaction that has committed when the method
returns: a process that dies mid-session loses nothing that a call had finished, and leaves
nothing half-written.

A running session holds a *lease*: :meth:`Record.start_session` gives it one of :data:`LEASE`
seconds and the process that runs it renews it (:meth:`Record.renew`, every :data:`RENEW_EVERY`
s). While the lease holds, the patient's next session is refused (:class:`SessionRunning`): a
patient has at most one running session, which a unique index on the running sessions makes
race-free on both databases. A session whose lease has expired, or whose process is known to
have ended (the same machine: same boot, same process namespace, and no process of that ID and
start time), was left running by a process that died: opening the record marks it interrupted
(:meth:`Record.reap`), keeping everything it recorded.

Values stored as JSON (notes, configs, summaries, metrics, event details, calibrations) must be
JSON-able. numpy scalars and arrays become plain Python numbers and (nested) lists; NaN and
±inf become JSON ``null`` (JSON has no NaN and PostgreSQL's ``jsonb`` refuses it), so a list of
metrics read back as ``np.asarray(values, dtype=float)`` has NaN where it had a non-finite value.
Mappings need string keys (a JSON object has no others, and converting an integer key to a
string would not round-trip). Anything else (a datetime, bytes, a complex number) is a
``TypeError``. Timestamps are timezone-aware UTC datetimes, written and read.

Examples
--------
>>> with Record(tmp / "record.sqlite") as record:  # doctest: +SKIP
...     record.add_patient("P-0042", {"stiffness": [2.0, 1.5]})
...     sid = record.start_session("P-0042", "passive-standard", toml_text, simulated=True, config={})
...     pid = record.start_phase(sid, 0, "warm up", "warm_up")
...     record.add_repetition(pid, 0, block=0, metrics={"rom": 0.8, "rms_error": 0.01})
...     record.end_phase(pid, {"repetitions": 1})
...     record.end_session(sid, "completed", {"repetitions": 1})
"""

from __future__ import annotations

import functools
import io
import json
import math
import os
import re
import socket
import threading
import unicodedata
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass
from datetime import datetime, timedelta, timezone
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import sqlalchemy as sa
from sqlalchemy import orm
from sqlalchemy.dialects import postgresql
from sqlalchemy.engine import URL, make_url

if TYPE_CHECKING:
    from alembic.config import Config

__all__ = [
    "EVENT_KINDS",
    "LEASE",
    "LOCK_WAIT",
    "MIGRATIONS",
    "PATIENT_ID_LENGTH",
    "PHASE_KINDS",
    "RENEW_EVERY",
    "STATUSES",
    "LearnedState",
    "Record",
    "RecordError",
    "SessionRunning",
    "alembic_config",
    "check_patient_id",
    "open_engine",
    "resolve_url",
    "shown_patient_id",
]

MIGRATIONS = Path(__file__).resolve().parent / "migrations"
"""The Alembic script directory shipped with the package (``env.py``, ``versions/``)."""

STATUSES = ("running", "completed", "interrupted", "stopped")
"""A session's status: ``"running"`` until it ends as one of the other three."""

PHASE_KINDS = ("zero_force_sensor", "prom_check", "stretch_test", "warm_up", "exercise", "cool_down", "rest")
"""The kinds of phase a session is made of, in the order a protocol usually runs them."""

EVENT_KINDS = ("force_limit_yield", "force_limit_stop", "progression", "back_off", "interrupted")
"""Event kinds the package writes; an event's kind is free text, these are the known ones."""

PATIENT_ID_LENGTH = 128
"""The longest patient ID, in characters (the ``patients.id`` column's length)."""

LEASE = 30.0
"""How long a running session's lease lasts (s) unless its process renews it."""

RENEW_EVERY = 5.0
"""How often the process running a session renews its lease (s): six renewals may be missed (a
process starved of CPU, a database busy for a while) before the lease expires."""

LOCK_WAIT = 10.0
"""How long a write waits for an SQLite record that another process holds locked (s) before it
gives up with a one-line error."""

_SQLITE_MAGIC = b"SQLite format 3\x00"
# one key for the whole package: two processes opening one PostgreSQL record at once take turns
# to migrate it instead of both creating the tables
_MIGRATION_LOCK = 0x72656861  # "reha"
_PASSWORD_IN_URL = re.compile(r"(://[^:/@]*:)[^@]*@")
_PASSWORD_IN_DSN = re.compile(r"(password\s*=\s*)('[^']*'|\S+)", re.IGNORECASE)


class _Deferral:
    """The main thread's record transactions in progress and the stop signal's exception that
    came during one (:func:`signals_deferred`)."""

    depth = 0
    pending: BaseException | None = None


_DEFERRAL = _Deferral()


@contextmanager
def signals_deferred() -> Iterator[None]:
    """While the block runs in the main thread, :func:`defer_or_raise` keeps a stop signal's
    exception for its end: raised from a signal handler in the middle of a database call, it
    would leave the driver's connection mid-query (PostgreSQL: "can't change 'autocommit' now:
    connection in transaction status ACTIVE") and the record's closing would fail.

    Yields
    ------
    None
        The block runs with the signal's exception deferred.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    _DEFERRAL.depth += 1
    try:
        yield
    finally:
        _DEFERRAL.depth -= 1
        if _DEFERRAL.depth == 0 and _DEFERRAL.pending is not None:
            # the signal's stop, once the transaction is over (before an error of the block's own)
            pending, _DEFERRAL.pending = _DEFERRAL.pending, None
            raise pending


def defer_or_raise(exc: BaseException) -> None:
    """From a signal handler: ``exc`` kept for the end of the record's transaction in progress,
    or raised now when there is none.

    Parameters
    ----------
    exc : BaseException
        What the signal ends the work with (e.g. :class:`~rehab_ilc.therapy.runner.Terminated`).

    Raises
    ------
    BaseException
        ``exc``, when no transaction is in progress.
    """
    if _DEFERRAL.depth > 0:
        _DEFERRAL.pending = _DEFERRAL.pending or exc
        return
    raise exc


class RecordError(RuntimeError):
    """The record cannot be opened or written: a one-line message that names ``--db`` (the
    command-line option that gives the record) and never the password."""


class SessionRunning(RecordError):
    """The patient has a session running in another process, which holds its lease."""


# --- column types ------------------------------------------------------------------------------


class UTCDateTime(sa.TypeDecorator[datetime]):
    """A timezone-aware UTC timestamp on every backend.

    SQLite has no timezone-aware type: the value is stored as naive UTC and given its timezone
    back when read. PostgreSQL's ``timestamptz`` is read in the server's zone and converted.
    """

    impl = sa.DateTime(timezone=True)
    cache_ok = True

    def process_bind_param(self, value: datetime | None, dialect: sa.Dialect) -> datetime | None:
        if value is None:
            return None
        if value.tzinfo is None:
            raise ValueError(f"a naive datetime ({value}) has no timezone: give it one (UTC)")
        value = value.astimezone(timezone.utc)
        return value.replace(tzinfo=None) if dialect.name == "sqlite" else value

    def process_result_value(self, value: datetime | None, dialect: sa.Dialect) -> datetime | None:
        if value is None:
            return None
        if value.tzinfo is None:
            return value.replace(tzinfo=timezone.utc)
        return value.astimezone(timezone.utc)


def _json_type() -> sa.types.TypeEngine[Any]:
    # jsonb on PostgreSQL (indexable, compact); SQL NULL, not JSON null, for an absent value
    return sa.JSON(none_as_null=True).with_variant(postgresql.JSONB(none_as_null=True), "postgresql")


# --- the schema -------------------------------------------------------------------------------


class Base(orm.DeclarativeBase):
    """The record's tables. The migrations in :data:`MIGRATIONS` create the same schema (a test
    compares the two), so a change here goes with a new revision there."""

    metadata = sa.MetaData(
        naming_convention={
            "ix": "ix_%(table_name)s_%(column_0_N_name)s",
            "uq": "uq_%(table_name)s_%(column_0_N_name)s",
            "ck": "ck_%(table_name)s_%(constraint_name)s",
            "fk": "fk_%(table_name)s_%(column_0_name)s_%(referred_table_name)s",
            "pk": "pk_%(table_name)s",
        }
    )
    type_annotation_map = {datetime: UTCDateTime(), dict[str, Any]: _json_type()}


def _in(column: str, values: tuple[str, ...]) -> str:
    return f"{column} IN ({', '.join(repr(v) for v in values)})"


class Patient(Base):
    """A patient, by the ID the clinic gives them."""

    __tablename__ = "patients"
    id: orm.Mapped[str] = orm.mapped_column(sa.String(128), primary_key=True)
    created_at: orm.Mapped[datetime]
    notes: orm.Mapped[dict[str, Any]]


_RUNNING = sa.text("status = 'running'")


class TherapySession(Base):
    """One therapy session of a patient, numbered 1, 2, ... per patient; while it runs, the lease
    its process renews (``lease_expires``) and who that process is (``holder``: host, pid and
    what identifies the process on its machine)."""

    __tablename__ = "sessions"
    __table_args__ = (
        sa.UniqueConstraint("patient_id", "number"),
        sa.CheckConstraint(_in("status", STATUSES), name="status"),
        sa.Index(None, "status"),
        # one running session per patient, whatever two processes do at the same moment
        sa.Index(
            "uq_sessions_running_patient_id",
            "patient_id",
            unique=True,
            sqlite_where=_RUNNING,
            postgresql_where=_RUNNING,
        ),
    )
    id: orm.Mapped[int] = orm.mapped_column(primary_key=True)
    patient_id: orm.Mapped[str] = orm.mapped_column(sa.ForeignKey("patients.id"))
    number: orm.Mapped[int]
    protocol: orm.Mapped[str] = orm.mapped_column(sa.String(200))
    protocol_toml: orm.Mapped[str] = orm.mapped_column(sa.Text)
    started_at: orm.Mapped[datetime]
    ended_at: orm.Mapped[datetime | None]
    status: orm.Mapped[str] = orm.mapped_column(sa.String(16))
    simulated: orm.Mapped[bool]
    config: orm.Mapped[dict[str, Any]]
    summary: orm.Mapped[dict[str, Any] | None]
    lease_expires: orm.Mapped[datetime | None]
    holder: orm.Mapped[dict[str, Any] | None]


class Phase(Base):
    """A phase of a session, at its place (``index``) in the session."""

    __tablename__ = "phases"
    __table_args__ = (
        sa.UniqueConstraint("session_id", "index"),
        sa.CheckConstraint(_in("kind", PHASE_KINDS), name="kind"),
    )
    id: orm.Mapped[int] = orm.mapped_column(primary_key=True)
    session_id: orm.Mapped[int] = orm.mapped_column(sa.ForeignKey("sessions.id"))
    index: orm.Mapped[int]
    name: orm.Mapped[str] = orm.mapped_column(sa.String(200))
    kind: orm.Mapped[str] = orm.mapped_column(sa.String(32))
    started_at: orm.Mapped[datetime]
    ended_at: orm.Mapped[datetime | None]
    summary: orm.Mapped[dict[str, Any] | None]


class Repetition(Base):
    """A repetition of a phase, with its metrics."""

    __tablename__ = "repetitions"
    __table_args__ = (sa.UniqueConstraint("phase_id", "index"),)
    id: orm.Mapped[int] = orm.mapped_column(primary_key=True)
    phase_id: orm.Mapped[int] = orm.mapped_column(sa.ForeignKey("phases.id"))
    index: orm.Mapped[int]
    block: orm.Mapped[int]
    started_at: orm.Mapped[datetime]
    metrics: orm.Mapped[dict[str, Any]]
    completed: orm.Mapped[bool]


class Event(Base):
    """Something that happened in a session: the safety supervisor acting, a progression step."""

    __tablename__ = "events"
    __table_args__ = (sa.Index(None, "session_id", "time"), sa.Index(None, "phase_id"), sa.Index(None, "kind"))
    id: orm.Mapped[int] = orm.mapped_column(primary_key=True)
    session_id: orm.Mapped[int] = orm.mapped_column(sa.ForeignKey("sessions.id"))
    phase_id: orm.Mapped[int | None] = orm.mapped_column(sa.ForeignKey("phases.id"))
    time: orm.Mapped[float] = orm.mapped_column(sa.Float)
    at: orm.Mapped[datetime]
    kind: orm.Mapped[str] = orm.mapped_column(sa.String(64))
    detail: orm.Mapped[dict[str, Any]]


class LearnedStateRow(Base):
    """What a session learned for an exercise, to start the patient's next session from."""

    __tablename__ = "learned_states"
    __table_args__ = (sa.Index(None, "patient_id", "exercise"), sa.Index(None, "session_id"))
    id: orm.Mapped[int] = orm.mapped_column(primary_key=True)
    patient_id: orm.Mapped[str] = orm.mapped_column(sa.ForeignKey("patients.id"))
    exercise: orm.Mapped[str] = orm.mapped_column(sa.Text)
    session_id: orm.Mapped[int] = orm.mapped_column(sa.ForeignKey("sessions.id"))
    saved_at: orm.Mapped[datetime]
    theta: orm.Mapped[bytes | None] = orm.mapped_column(sa.LargeBinary)
    u_ff: orm.Mapped[bytes | None] = orm.mapped_column(sa.LargeBinary)
    shapes: orm.Mapped[dict[str, Any]]
    calibration: orm.Mapped[dict[str, Any]]


@dataclass(frozen=True, eq=False)
class LearnedState:
    """A learned state as stored: the arrays exactly as saved (bit for bit), the calibration of
    the session that learned them, and where they come from.

    Attributes
    ----------
    theta, u_ff : numpy.ndarray or None
        The adaptive law's parameter estimates and the learned feedforward, as saved.
    calibration : dict
        The calibration measured in that session (e.g. passive stiffness per joint).
    session_id : int
        The session that learned them.
    saved_at : datetime
        When they were saved (UTC).
    patient_id, exercise : str
        Whose and for which exercise.
    id : int
        The row's ID.
    """

    theta: np.ndarray | None
    u_ff: np.ndarray | None
    calibration: dict[str, Any]
    session_id: int
    saved_at: datetime
    patient_id: str
    exercise: str
    id: int


# --- values -----------------------------------------------------------------------------------


def _now() -> datetime:
    return datetime.now(timezone.utc)


def _plain(value: Any, where: str) -> Any:
    """``value`` as plain JSON-able Python: numpy made plain, non-finite floats made ``None``."""
    if isinstance(value, np.generic):
        value = value.item()
    if value is None or isinstance(value, (bool, str)):
        return value
    if isinstance(value, int):
        return int(value)
    if isinstance(value, float):
        return float(value) if math.isfinite(value) else None
    if isinstance(value, np.ndarray):
        return _plain(value.tolist(), where)
    if isinstance(value, Mapping):
        bad = [k for k in value if not isinstance(k, str)]
        if bad:
            raise TypeError(f"{where}: the key {bad[0]!r} is not a string (JSON objects have string keys only)")
        return {str(k): _plain(v, f"{where}[{k!r}]") for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v, f"{where}[{i}]") for i, v in enumerate(value)]
    raise TypeError(f"{where}: a {type(value).__name__} is not JSON-able")


def _seconds(value: Any, name: str) -> float:
    seconds = float(value)
    if not 0.0 < seconds < math.inf:
        raise ValueError(f"{name}: a positive, finite number of seconds, not {value!r}")
    return seconds


def _mapping(value: Mapping[str, Any] | None, where: str) -> dict[str, Any]:
    if value is None:
        return {}
    if not isinstance(value, Mapping):
        raise TypeError(f"{where} must be a mapping, not a {type(value).__name__}")
    result: dict[str, Any] = _plain(value, where)
    return result


def _encode(array: Any, name: str) -> tuple[bytes | None, dict[str, Any] | None]:
    if array is None:
        return None, None
    a = np.asarray(array)
    if a.dtype.hasobject:
        raise TypeError(f"{name}: an array of Python objects cannot be stored (numeric arrays only)")
    buffer = io.BytesIO()
    np.save(buffer, a, allow_pickle=False)
    return buffer.getvalue(), {"shape": list(a.shape), "dtype": a.dtype.str}


def _decode(data: bytes | None) -> np.ndarray | None:
    if data is None:
        return None
    array: np.ndarray = np.load(io.BytesIO(data), allow_pickle=False)
    return array


def _one_line(err: BaseException) -> str:
    """The first line of a driver's message, which may run to several (hints, a caret line)."""
    orig = getattr(err, "orig", None) or err
    lines = [line.strip() for line in str(orig).splitlines() if line.strip()]
    return lines[0] if lines else type(orig).__name__


def _mask(text: str) -> str:
    return _PASSWORD_IN_URL.sub(r"\1***@", text)


# --- opening ----------------------------------------------------------------------------------


def resolve_url(url_or_path: str | os.PathLike[str]) -> URL:
    """The SQLAlchemy URL of a record given as a path or a URL, checked as far as can be done
    without connecting.

    Parameters
    ----------
    url_or_path : str or os.PathLike
        A file path (``record.sqlite``: made absolute, its directory must exist), a
        ``sqlite:///PATH`` URL, or a ``postgresql://`` / ``postgresql+psycopg://`` URL
        (plain ``postgresql://`` and ``postgres://`` mean the psycopg 3 driver).

    Returns
    -------
    sqlalchemy.engine.URL

    Raises
    ------
    RecordError
        Not a URL of a supported database, a directory that does not exist, a path that is a
        directory, or a file that is not an SQLite database.
    """
    text = os.fspath(url_or_path)
    if "://" not in text:
        path = Path(text).expanduser().absolute()
        _check_sqlite_path(path, text)
        return URL.create("sqlite", database=str(path))
    try:
        url = make_url(text)
    except sa.exc.ArgumentError:
        raise RecordError(f"--db {_mask(text)}: not a database URL (give a file path or a postgresql:// URL)") from None
    if url.drivername in ("postgresql", "postgres", "postgresql+psycopg"):
        return url.set(drivername="postgresql+psycopg")
    if url.drivername in ("sqlite", "sqlite+pysqlite"):
        if url.database and url.database != ":memory:" and not url.database.startswith("file:"):
            _check_sqlite_path(Path(url.database).absolute(), _mask(text))
        return url
    raise RecordError(
        f"--db {_mask(text)}: {url.drivername} is not supported (give a file path, sqlite:///PATH or postgresql://...)"
    )


def _check_sqlite_path(path: Path, given: str) -> None:
    if path.is_dir():
        raise RecordError(f"--db {given}: is a directory, not a record file")
    if not path.parent.is_dir():
        raise RecordError(f"--db {given}: the directory {path.parent} does not exist")
    if path.is_file() and path.stat().st_size:
        try:
            with path.open("rb") as f:
                head = f.read(len(_SQLITE_MAGIC))
        except OSError as err:
            raise RecordError(f"--db {given}: cannot read it ({err.strerror})") from None
        if head != _SQLITE_MAGIC:
            raise RecordError(f"--db {given}: is not a patient record (not an SQLite database)")


def _sqlite_read_only(url: URL) -> bool:
    """Whether this user cannot write an SQLite record's file or its directory (the journal)."""
    if url.get_backend_name() != "sqlite" or not url.database or url.database == ":memory:":
        return False
    if url.database.startswith("file:"):
        return "mode=ro" in url.database
    path = Path(url.database)
    target = path if path.exists() else path.parent
    return not (os.access(target, os.W_OK) and os.access(path.parent, os.W_OK | os.X_OK))


def open_engine(url_or_path: str | os.PathLike[str] | URL) -> sa.Engine:
    """An engine for a record: on SQLite, foreign keys enforced, transactions that take the
    write lock at ``BEGIN`` and DDL inside them; on PostgreSQL, psycopg 3 with a connect timeout.

    Parameters
    ----------
    url_or_path : str, os.PathLike or sqlalchemy.engine.URL
        As for :func:`resolve_url`.

    Returns
    -------
    sqlalchemy.Engine
    """
    url = url_or_path if isinstance(url_or_path, URL) else resolve_url(url_or_path)
    dumps = functools.partial(json.dumps, allow_nan=False)  # values are made plain first: a NaN here is a bug
    if url.get_backend_name() == "postgresql":
        # an unreachable host fails within seconds rather than at the operating system's timeout
        connect_args = {} if "connect_timeout" in url.query else {"connect_timeout": 10}
        return sa.create_engine(url, json_serializer=dumps, pool_pre_ping=True, connect_args=connect_args)
    # a record another process holds locked: wait a bounded time, then a one-line error
    engine = sa.create_engine(url, json_serializer=dumps, connect_args={"timeout": LOCK_WAIT})

    @sa.event.listens_for(engine, "connect")
    def _connect(dbapi_connection: Any, _record: Any) -> None:
        # the sqlite3 module's own transaction handling leaves DDL outside transactions: turn it
        # off and begin them ourselves (below), so that a migration is all or nothing
        dbapi_connection.isolation_level = None
        cursor = dbapi_connection.cursor()
        cursor.execute("PRAGMA foreign_keys = ON")
        cursor.close()

    @sa.event.listens_for(engine, "begin")
    def _begin(connection: sa.Connection) -> None:
        # IMMEDIATE takes the write lock at once: two writers wait for each other (busy timeout)
        # instead of one failing when its read lock cannot be upgraded
        connection.exec_driver_sql("BEGIN IMMEDIATE")

    return engine


def alembic_config(url_or_path: str | os.PathLike[str] | URL, connection: sa.Connection | None = None) -> Config:
    """An Alembic configuration for a record, with the migrations shipped in the package: no
    ``alembic.ini`` needed.

    Parameters
    ----------
    url_or_path : str, os.PathLike or sqlalchemy.engine.URL
        The record, as for :func:`resolve_url`.
    connection : sqlalchemy.Connection, optional
        A connection the migrations run on (in its transaction); without one, ``env.py`` opens
        its own with :func:`open_engine`.

    Returns
    -------
    alembic.config.Config
        For ``alembic.command``: ``command.upgrade(alembic_config("record.sqlite"), "head")``.
    """
    from alembic.config import Config

    url = url_or_path if isinstance(url_or_path, URL) else resolve_url(url_or_path)
    config = Config()
    config.set_main_option("script_location", str(MIGRATIONS))
    # the option is interpolated by configparser: a % in the URL (an escaped password) is doubled
    config.set_main_option("sqlalchemy.url", url.render_as_string(hide_password=False).replace("%", "%%"))
    if connection is not None:
        config.attributes["connection"] = connection
    return config


# --- the record -------------------------------------------------------------------------------


class _Conflict(RecordError):
    """A unique constraint refused a row (a race that a retry can settle)."""


class _NoPrivilege(RecordError):
    """The database refused this user a write (PostgreSQL's ``insufficient_privilege``)."""


class Record:
    """A patient record in an SQLite file or a PostgreSQL database.

    Opening it migrates the schema to the newest revision. Each method is a transaction that
    has committed when it returns.

    Parameters
    ----------
    url_or_path : str or os.PathLike
        ``record.sqlite`` or any path (an SQLite file, created if absent; its directory must
        exist), ``sqlite:///PATH``, or ``postgresql://user:password@host:port/database``
        (``postgresql://`` means psycopg 3; ``postgresql+psycopg://`` is the same).
    create : bool, default True
        Whether a record may be made here: an SQLite file created and an empty database given
        the record's schema. ``False`` (what reading a record asks for) refuses a file that
        does not exist and a database without the schema, so that a mistyped name is an error,
        not a new, empty record.

    Attributes
    ----------
    url : str
        The database URL with any password masked (``***``).
    read_only : bool
        Whether this user cannot write the SQLite file (or its directory, where SQLite keeps its
        journal), or is a PostgreSQL role that may only read it (``SELECT``): the record can be
        read, nothing written, nothing mended (no running session is reaped).
    reaped : list of dict
        The sessions that opening the record found left running by a process that ended, now
        marked interrupted: ``{"id", "patient_id", "number", "reason"}``.

    Raises
    ------
    RecordError
        A one-line message naming ``--db``: a directory that does not exist, a file that is not
        a record, a server that cannot be reached or refuses the login, a record written by a
        newer version of the package, a record another process holds locked for longer than
        :data:`LOCK_WAIT`; with ``create=False``, no record there.
    """

    def __init__(self, url_or_path: str | os.PathLike[str], *, create: bool = True) -> None:
        self._url = resolve_url(url_or_path)
        self._create = create
        if not create and self._url.get_backend_name() == "sqlite":
            path = self._url.database or ""
            if path in ("", ":memory:") or (not path.startswith("file:") and not Path(path).is_file()):
                raise RecordError(
                    f"--db {os.fspath(url_or_path)}: no record there (the file does not exist); "
                    "`rehab-ilc therapy run` makes one"
                )
        self.url: str = self._url.render_as_string(hide_password=True)
        self.read_only: bool = _sqlite_read_only(self._url)
        self.reaped: list[dict[str, Any]] = []
        self._engine: sa.Engine | None = open_engine(self._url)
        self._sessions = orm.sessionmaker(self._engine, expire_on_commit=False)
        try:
            self._migrate()
            if not self.read_only:
                try:
                    self.reaped = self.reap()
                except _NoPrivilege:  # a role that may only read (the reaping locks rows to update them)
                    self.read_only = True
        except BaseException:
            self._engine.dispose()
            self._engine = None
            raise

    def __repr__(self) -> str:
        return f"Record({self.url!r})"

    def __enter__(self) -> Record:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Close the record's connections (again: nothing)."""
        if self._engine is not None:
            self._engine.dispose()
            self._engine = None

    # --- internals ----------------------------------------------------------------------------

    def _db_error(self, err: BaseException) -> RecordError:
        # a driver's message quotes the password only inside a URL or a DSN's password=...; any
        # other occurrence of its characters ("port" in "port 1 failed") is the message's own
        message = _PASSWORD_IN_DSN.sub(r"\1***", _mask(_one_line(err)))
        if getattr(getattr(err, "orig", None), "sqlstate", None) == "42501":  # insufficient_privilege
            return _NoPrivilege(f"--db {self.url}: this database user may not write the record ({message})")
        if isinstance(err, sa.exc.OperationalError) and self._url.get_backend_name() == "postgresql":
            return RecordError(f"--db {self.url}: cannot use the database server: {message}")
        if "database is locked" in message:
            return RecordError(
                f"--db {self.url}: another process holds the record locked (waited {LOCK_WAIT:g} s): try again "
                "when it has finished"
            )
        if "readonly database" in message:
            return RecordError(f"--db {self.url}: the record is read-only for this user ({message})")
        return RecordError(f"--db {self.url}: {message}")

    @contextmanager
    def _tx(self) -> Iterator[orm.Session]:
        """One transaction, committed on leaving; database errors as :class:`RecordError`. A stop
        signal's exception that comes meanwhile is raised when it is over (:func:`signals_deferred`)."""
        if self._engine is None:
            raise RecordError(f"--db {self.url}: the record is closed")
        try:
            with signals_deferred(), self._sessions.begin() as session:
                yield session
        except sa.exc.IntegrityError as err:
            raise _Conflict(
                f"--db {self.url}: refused (a duplicate or a dangling reference): {_one_line(err)}"
            ) from None
        except sa.exc.DBAPIError as err:
            raise self._db_error(err) from None

    def _migrate(self) -> None:
        from alembic import command
        from alembic.runtime.migration import MigrationContext
        from alembic.script import ScriptDirectory

        assert self._engine is not None
        try:
            with self._engine.begin() as connection:
                if connection.dialect.name == "postgresql":
                    connection.execute(sa.select(sa.func.pg_advisory_xact_lock(_MIGRATION_LOCK)))
                config = alembic_config(self._url, connection)
                current = MigrationContext.configure(connection).get_current_revision()
                if current is None:
                    # an empty alembic_version is a record downgraded to nothing: it may be upgraded
                    tables = [t for t in sa.inspect(connection).get_table_names() if t != "alembic_version"]
                    if tables:
                        raise RecordError(
                            f"--db {self.url}: is not a patient record (it holds other tables: {', '.join(tables[:3])})"
                        )
                    if not self._create:
                        raise RecordError(
                            f"--db {self.url}: no record there (the database has no patient record's schema); "
                            "`rehab-ilc therapy run` makes one"
                        )
                elif current not in {s.revision for s in ScriptDirectory.from_config(config).walk_revisions()}:
                    raise RecordError(
                        f"--db {self.url}: the record's schema ({current}) is newer than this rehab_ilc knows: "
                        "upgrade rehab_ilc"
                    )
                command.upgrade(config, "head")
        except RecordError:
            raise
        except sa.exc.DBAPIError as err:
            if isinstance(err, sa.exc.DatabaseError) and "not a database" in str(err.orig):
                raise RecordError(f"--db {self.url}: is not a patient record ({_one_line(err)})") from None
            raise self._db_error(err) from None
        except Exception as err:  # alembic's CommandError, an unknown revision in the history
            from alembic.util import CommandError

            if isinstance(err, CommandError):
                raise RecordError(f"--db {self.url}: cannot migrate the record: {_one_line(err)}") from None
            raise

    @staticmethod
    def _get(session: orm.Session, cls: type[Any], key: Any, what: str) -> Any:
        row = session.get(cls, key)
        if row is None:
            raise RecordError(f"no {what} {key!r} in the record")
        return row

    @staticmethod
    def _running(row: TherapySession) -> None:
        if row.status != "running":
            raise RecordError(f"session {row.id} of patient {row.patient_id} has ended ({row.status})")

    @staticmethod
    def _clock(session: orm.Session) -> datetime:
        """Now, by the database server's clock on PostgreSQL (the one every process that shares
        the record reads: leases do not depend on the clients' clocks agreeing), else this
        machine's."""
        if session.get_bind().dialect.name == "postgresql":
            now: datetime = session.scalar(sa.select(sa.func.clock_timestamp()))
            return now.astimezone(timezone.utc)
        return _now()

    @staticmethod
    def _left_running(row: TherapySession, now: datetime) -> str | None:
        """Why a running session's process is taken to have died, or None while it holds its lease."""
        if row.lease_expires is None:
            return "it holds no lease"
        if row.lease_expires <= now:
            expired = f"{row.lease_expires:%Y-%m-%dT%H:%M:%SZ}"
            return f"its lease expired at {expired} ({_who(row.holder)} stopped renewing it)"
        if _holder_ended(row.holder):
            return f"its process, {_who(row.holder)}, has ended"
        return None

    @staticmethod
    def _mark_interrupted(session: orm.Session, row: TherapySession, now: datetime, reason: str) -> None:
        row.status, row.ended_at = "interrupted", now
        elapsed = max((now - row.started_at).total_seconds(), 0.0)
        session.add(Event(session_id=row.id, time=elapsed, at=now, kind="interrupted", detail={"reason": reason}))

    def reap(self) -> list[dict[str, Any]]:
        """Mark interrupted every running session whose process has died: its lease expired, or
        its process (on this machine) has ended. Opening the record does this.

        Each gets an ``"interrupted"`` event whose reason says how it was found; everything it
        recorded stays.

        Returns
        -------
        list of dict
            The sessions marked: ``{"id", "patient_id", "number", "reason"}``.
        """
        query = (
            sa.select(TherapySession).where(TherapySession.status == "running").order_by(TherapySession.id)
        ).with_for_update()
        found = []
        with self._tx() as session:
            rows = list(session.scalars(query))
            if not rows:
                return []
            now = self._clock(session)
            for row in rows:
                reason = self._left_running(row, now)
                if reason is not None:
                    reason = f"{reason}; found when the record was opened"
                    self._mark_interrupted(session, row, now, reason)
                    found.append({"id": row.id, "patient_id": row.patient_id, "number": row.number, "reason": reason})
        return found

    def renew(self, session_id: int, lease: float = LEASE) -> bool:
        """Renew a running session's lease for ``lease`` seconds from now.

        Parameters
        ----------
        session_id : int
            The session's ID.
        lease : float, optional
            Seconds the lease lasts from now unless renewed again (default :data:`LEASE`).

        Returns
        -------
        bool
            False when the session is no longer running (it ended, or was found dead and marked
            interrupted): its process must stop writing to it.

        Raises
        ------
        ValueError
            ``lease`` is not a positive, finite number of seconds.
        """
        seconds = _seconds(lease, "lease")
        with self._tx() as session:
            row = session.get(TherapySession, session_id, with_for_update=True)
            if row is None or row.status != "running":
                return False
            row.lease_expires = self._clock(session) + timedelta(seconds=seconds)
            return True

    # --- patients -----------------------------------------------------------------------------

    def add_patient(self, patient_id: str, notes: Mapping[str, Any] | None = None) -> bool:
        """Add a patient unless they are in the record already (get-or-create).

        An existing patient is left exactly as they are: their notes are not updated, whatever
        ``notes`` says; compare with :meth:`patient` where that matters.

        Parameters
        ----------
        patient_id : str
            The patient's ID as the clinic gives it (:func:`check_patient_id`: 1 to 128
            printable characters, no spaces at either end; a ``ValueError`` otherwise).
        notes : mapping, optional
            JSON-able notes, e.g. a simulated patient's parameters.

        Returns
        -------
        bool
            Whether the patient was added (False: they were there).
        """
        check_patient_id(patient_id)
        plain = _mapping(notes, "notes")
        try:
            with self._tx() as session:
                if session.get(Patient, patient_id) is not None:
                    return False
                session.add(Patient(id=patient_id, created_at=_now(), notes=plain))
        except _Conflict:  # added meanwhile by another process: got, not created
            return False
        return True

    def patient(self, patient_id: str) -> dict[str, Any] | None:
        """The patient, or None if not in the record.

        Parameters
        ----------
        patient_id : str
            The patient's ID.

        Returns
        -------
        dict or None
            ``{"id", "created_at", "notes"}`` (``created_at`` a UTC datetime), or None.
        """
        with self._tx() as session:
            row = session.get(Patient, patient_id)
            return None if row is None else {"id": row.id, "created_at": row.created_at, "notes": row.notes}

    def patients(self) -> list[dict[str, Any]]:
        """Every patient, by ID.

        Returns
        -------
        list of dict
            ``{"id", "created_at", "notes", "sessions" (how many), "last_session_at" (when the
            latest started, or None)}`` per patient.
        """
        count = sa.func.count(TherapySession.id)
        last = sa.func.max(TherapySession.started_at)
        query = (
            sa.select(Patient, count, last)
            .outerjoin(TherapySession, TherapySession.patient_id == Patient.id)
            .group_by(Patient.id)
            .order_by(Patient.id)
        )
        with self._tx() as session:
            return [
                {"id": p.id, "created_at": p.created_at, "notes": p.notes, "sessions": n, "last_session_at": t}
                for p, n, t in session.execute(query)
            ]

    # --- sessions -----------------------------------------------------------------------------

    def start_session(
        self,
        patient_id: str,
        protocol: str,
        protocol_toml: str,
        simulated: bool,
        config: Mapping[str, Any],
        lease: float = LEASE,
    ) -> int:
        """Start a session of a patient: numbered one more than their latest, status running,
        holding a lease of ``lease`` seconds that its process renews (:meth:`renew`).

        A running session of the patient whose lease holds refuses the new one
        (:class:`SessionRunning`); one whose process has died is marked interrupted first. The
        check and the new row are one transaction, and a unique index on the running sessions
        settles two processes that start at the same moment: one of them is refused.

        Parameters
        ----------
        patient_id : str
            A patient in the record.
        protocol : str
            The protocol's name.
        protocol_toml : str
            The resolved protocol, as TOML text.
        simulated : bool
            Whether the session runs on a simulated patient.
        config : mapping
            JSON-able configuration the session runs with.
        lease : float
            Seconds the lease lasts unless renewed (:data:`LEASE`).

        Returns
        -------
        int
            The session's ID (not its number: see :meth:`sessions`).

        Raises
        ------
        SessionRunning
            The patient has a session running whose lease holds.
        """
        plain = _mapping(config, "config")
        if not isinstance(protocol_toml, str):
            raise TypeError(f"protocol_toml must be TOML text, not a {type(protocol_toml).__name__}")
        seconds = _seconds(lease, "lease")
        holder = _this_process()
        running = (
            sa.select(TherapySession)
            .where(TherapySession.patient_id == patient_id, TherapySession.status == "running")
            .with_for_update()
        )
        for attempt in range(5):
            try:
                with self._tx() as session:
                    self._get(session, Patient, patient_id, "patient")
                    others = list(session.scalars(running))
                    now = self._clock(session)
                    for other in others:
                        reason = self._left_running(other, now)
                        if reason is None:
                            assert other.lease_expires is not None
                            raise SessionRunning(
                                f"--db {self.url}: patient {patient_id} has session {other.number} running "
                                f"({_who(other.holder)}, its lease renewed until "
                                f"{other.lease_expires:%Y-%m-%dT%H:%M:%SZ}): one session per patient at a time; "
                                "wait for it to end, or stop it"
                            )
                        reason = f"{reason}; found when the patient's next session started"
                        self._mark_interrupted(session, other, now, reason)
                        self.reaped.append(
                            {"id": other.id, "patient_id": patient_id, "number": other.number, "reason": reason}
                        )
                    latest = session.scalar(
                        sa.select(sa.func.max(TherapySession.number)).where(TherapySession.patient_id == patient_id)
                    )
                    row = TherapySession(
                        patient_id=patient_id,
                        number=(latest or 0) + 1,
                        protocol=str(protocol),
                        protocol_toml=protocol_toml,
                        started_at=_now(),
                        ended_at=None,
                        status="running",
                        simulated=bool(simulated),
                        config=plain,
                        summary=None,
                        lease_expires=now + timedelta(seconds=seconds),
                        holder=holder,
                    )
                    session.add(row)
                    session.flush()
                    return row.id
            except _Conflict:  # another process started one at the same moment: look again
                if attempt == 4:
                    raise
        raise AssertionError("unreachable")

    def end_session(self, session_id: int, status: str, summary: Mapping[str, Any]) -> None:
        """End a running session as ``"completed"``, ``"stopped"`` or ``"interrupted"``.

        Parameters
        ----------
        session_id : int
            The session's ID.
        status : str
            How it ended: ``"completed"``, ``"stopped"`` or ``"interrupted"``.
        summary : mapping
            JSON-able summary of the session.

        Raises
        ------
        RecordError
            No such session, or it has ended already.
        ValueError
            ``status`` is not one of the three.
        """
        if status not in STATUSES[1:]:
            raise ValueError(f"a session ends as one of {', '.join(STATUSES[1:])}, not {status!r}")
        plain = _mapping(summary, "summary")
        with self._tx() as session:
            row: TherapySession = self._get(session, TherapySession, session_id, "session")
            self._running(row)
            row.status, row.ended_at, row.summary = status, _now(), plain

    def interrupted(self, session_id: int, reason: str) -> None:
        """Mark a session that never ended (its process died) as interrupted.

        Sets the status and the end time and adds an ``"interrupted"`` event whose ``time`` is
        the seconds since the session started and whose detail is ``{"reason": reason}``. Its
        phases, repetitions and events stay; a phase that never ended keeps ``ended_at`` None.

        Parameters
        ----------
        session_id : int
            The session's ID.
        reason : str
            Why it is taken to have been interrupted (the event's detail).

        Raises
        ------
        RecordError
            No such session, or it has ended already.
        """
        with self._tx() as session:
            row: TherapySession = self._get(session, TherapySession, session_id, "session")
            self._running(row)
            self._mark_interrupted(session, row, self._clock(session), str(reason))

    def sessions(self, patient_id: str) -> list[dict[str, Any]]:
        """A patient's sessions by number.

        Parameters
        ----------
        patient_id : str
            The patient's ID.

        Returns
        -------
        list of dict
            ``{"id", "patient_id", "number", "protocol", "protocol_toml", "started_at",
            "ended_at", "status", "simulated", "config", "summary", "lease_expires", "holder"}``
            per session (empty for a patient not in the record).
        """
        query = sa.select(TherapySession).where(TherapySession.patient_id == patient_id).order_by(TherapySession.number)
        with self._tx() as session:
            return [
                {
                    "id": s.id,
                    "patient_id": s.patient_id,
                    "number": s.number,
                    "protocol": s.protocol,
                    "protocol_toml": s.protocol_toml,
                    "started_at": s.started_at,
                    "ended_at": s.ended_at,
                    "status": s.status,
                    "simulated": s.simulated,
                    "config": s.config,
                    "summary": s.summary,
                    "lease_expires": s.lease_expires,
                    "holder": s.holder,
                }
                for s in session.scalars(query)
            ]

    # --- phases, repetitions, events ----------------------------------------------------------

    def start_phase(self, session_id: int, index: int, name: str, kind: str) -> int:
        """Start a phase of a running session at place ``index``.

        Parameters
        ----------
        session_id : int
            The session's ID.
        index : int
            The phase's place in the session (unique there).
        name : str
            The phase's name.
        kind : str
            One of :data:`PHASE_KINDS`.

        Returns
        -------
        int
            The phase's ID.

        Raises
        ------
        ValueError
            ``kind`` is not one of :data:`PHASE_KINDS`.
        RecordError
            No such session, it has ended, or it has a phase at ``index`` already.
        """
        if kind not in PHASE_KINDS:
            raise ValueError(f"a phase's kind is one of {', '.join(PHASE_KINDS)}, not {kind!r}")
        with self._tx() as session:
            self._running(self._get(session, TherapySession, session_id, "session"))
            taken = session.scalar(sa.select(Phase.id).where(Phase.session_id == session_id, Phase.index == index))
            if taken is not None:
                raise RecordError(f"session {session_id} has a phase {index} already")
            row = Phase(
                session_id=session_id,
                index=int(index),
                name=str(name),
                kind=kind,
                started_at=_now(),
                ended_at=None,
                summary=None,
            )
            session.add(row)
            session.flush()
            return row.id

    def end_phase(self, phase_id: int, summary: Mapping[str, Any]) -> None:
        """End a phase with its summary.

        Parameters
        ----------
        phase_id : int
            The phase's ID.
        summary : mapping
            JSON-able summary of the phase.

        Raises
        ------
        RecordError
            No such phase, or it has ended already.
        """
        plain = _mapping(summary, "summary")
        with self._tx() as session:
            row: Phase = self._get(session, Phase, phase_id, "phase")
            if row.ended_at is not None:
                raise RecordError(f"phase {phase_id} has ended already")
            row.ended_at, row.summary = _now(), plain

    def _open_phase(self, session: orm.Session, phase_id: int) -> Phase:
        row: Phase = self._get(session, Phase, phase_id, "phase")
        if row.ended_at is not None:
            raise RecordError(f"phase {phase_id} has ended")
        self._running(self._get(session, TherapySession, row.session_id, "session"))
        return row

    def add_repetition(
        self,
        phase_id: int,
        index: int,
        block: int,
        metrics: Mapping[str, Any],
        completed: bool = True,
        started_at: datetime | None = None,
    ) -> int:
        """Add a repetition to a phase that has not ended (of a running session).

        Parameters
        ----------
        phase_id : int
            The phase.
        index : int
            Its place in the phase (unique there).
        block : int
            The progression block it belongs to.
        metrics : mapping
            JSON-able metrics: floats and lists of floats (rom, rms_error, sparc, ...).
        completed : bool
            False for a repetition cut short (by the safety supervisor, a stop).
        started_at : datetime, optional
            When it started (timezone-aware); by default, now.

        Returns
        -------
        int
            The repetition's ID.
        """
        plain = _mapping(metrics, "metrics")
        with self._tx() as session:
            self._open_phase(session, phase_id)
            taken = session.scalar(
                sa.select(Repetition.id).where(Repetition.phase_id == phase_id, Repetition.index == index)
            )
            if taken is not None:
                raise RecordError(f"phase {phase_id} has a repetition {index} already")
            row = Repetition(
                phase_id=phase_id,
                index=int(index),
                block=int(block),
                started_at=started_at or _now(),
                metrics=plain,
                completed=bool(completed),
            )
            session.add(row)
            session.flush()
            return row.id

    def add_event(
        self, session_id: int, kind: str, time: float, detail: Mapping[str, Any], phase_id: int | None = None
    ) -> int:
        """Add an event to a running session (optionally to one of its phases).

        Parameters
        ----------
        session_id : int
            The session.
        kind : str
            What happened (:data:`EVENT_KINDS` lists those the package writes).
        time : float
            Seconds since the session started (its own clock: simulated time in a simulation).
        detail : mapping
            JSON-able detail.
        phase_id : int, optional
            The phase it happened in, one of the session's.

        Returns
        -------
        int
            The event's ID.
        """
        plain = _mapping(detail, "detail")
        seconds = float(time)
        if not math.isfinite(seconds):
            raise ValueError(f"an event's time must be finite seconds, not {time!r}")
        with self._tx() as session:
            self._running(self._get(session, TherapySession, session_id, "session"))
            if phase_id is not None:
                phase: Phase = self._get(session, Phase, phase_id, "phase")
                if phase.session_id != session_id:
                    raise RecordError(f"phase {phase_id} is not a phase of session {session_id}")
            row = Event(session_id=session_id, phase_id=phase_id, time=seconds, at=_now(), kind=str(kind), detail=plain)
            session.add(row)
            session.flush()
            return row.id

    def phases(self, session_id: int) -> list[dict[str, Any]]:
        """A session's phases in order.

        Parameters
        ----------
        session_id : int
            The session's ID.

        Returns
        -------
        list of dict
            ``{"id", "session_id", "index", "name", "kind", "started_at", "ended_at", "summary"}``
            per phase, by index.
        """
        query = sa.select(Phase).where(Phase.session_id == session_id).order_by(Phase.index)
        with self._tx() as session:
            return [
                {
                    "id": p.id,
                    "session_id": p.session_id,
                    "index": p.index,
                    "name": p.name,
                    "kind": p.kind,
                    "started_at": p.started_at,
                    "ended_at": p.ended_at,
                    "summary": p.summary,
                }
                for p in session.scalars(query)
            ]

    def repetitions(self, session_id: int) -> list[dict[str, Any]]:
        """A session's repetitions, by phase and then by index.

        Parameters
        ----------
        session_id : int
            The session's ID.

        Returns
        -------
        list of dict
            ``{"id", "phase_id", "phase_index", "phase_name", "phase_kind", "index", "block",
            "started_at", "metrics", "completed"}`` per repetition.
        """
        query = (
            sa.select(Repetition, Phase.index, Phase.name, Phase.kind)
            .join(Phase, Repetition.phase_id == Phase.id)
            .where(Phase.session_id == session_id)
            .order_by(Phase.index, Repetition.index)
        )
        with self._tx() as session:
            return [
                {
                    "id": r.id,
                    "phase_id": r.phase_id,
                    "phase_index": phase_index,
                    "phase_name": name,
                    "phase_kind": kind,
                    "index": r.index,
                    "block": r.block,
                    "started_at": r.started_at,
                    "metrics": r.metrics,
                    "completed": r.completed,
                }
                for r, phase_index, name, kind in session.execute(query)
            ]

    def events(self, session_id: int) -> list[dict[str, Any]]:
        """A session's events by time.

        Parameters
        ----------
        session_id : int
            The session's ID.

        Returns
        -------
        list of dict
            ``{"id", "session_id", "phase_id", "time", "at", "kind", "detail"}`` per event
            (``time`` in s since the session started, ``at`` a UTC datetime).
        """
        query = sa.select(Event).where(Event.session_id == session_id).order_by(Event.time, Event.id)
        with self._tx() as session:
            return [
                {
                    "id": e.id,
                    "session_id": e.session_id,
                    "phase_id": e.phase_id,
                    "time": e.time,
                    "at": e.at,
                    "kind": e.kind,
                    "detail": e.detail,
                }
                for e in session.scalars(query)
            ]

    # --- learned state ------------------------------------------------------------------------

    def save_learned(
        self,
        patient_id: str,
        exercise: str,
        session_id: int,
        theta: np.ndarray | None,
        u_ff: np.ndarray | None,
        calibration: Mapping[str, Any],
    ) -> int:
        """Save what a session of the patient learned for an exercise.

        The arrays are stored as ``numpy.save`` bytes (no pickles) and come back bit for bit;
        earlier states of the same exercise stay in the record.

        Parameters
        ----------
        patient_id : str
            The patient.
        exercise : str
            A key naming the exercise (trajectory kind and parameters): what is learned for one
            exercise does not carry to another.
        session_id : int
            The patient's session that learned it.
        theta, u_ff : numpy.ndarray or None
            The parameter estimates and the learned feedforward (numeric arrays).
        calibration : mapping
            JSON-able calibration of that session, e.g. the passive stiffness per joint.

        Returns
        -------
        int
            The saved state's ID.
        """
        if not isinstance(exercise, str) or not exercise:
            raise ValueError(f"an exercise is named by a non-empty string, not {exercise!r}")
        plain = _mapping(calibration, "calibration")
        theta_bytes, theta_shape = _encode(theta, "theta")
        u_ff_bytes, u_ff_shape = _encode(u_ff, "u_ff")
        with self._tx() as session:
            self._get(session, Patient, patient_id, "patient")
            owner: TherapySession = self._get(session, TherapySession, session_id, "session")
            if owner.patient_id != patient_id:
                raise RecordError(f"session {session_id} is not a session of patient {patient_id}")
            row = LearnedStateRow(
                patient_id=patient_id,
                exercise=exercise,
                session_id=session_id,
                saved_at=_now(),
                theta=theta_bytes,
                u_ff=u_ff_bytes,
                shapes={"theta": theta_shape, "u_ff": u_ff_shape},
                calibration=plain,
            )
            session.add(row)
            session.flush()
            return row.id

    def load_learned(self, patient_id: str, exercise: str) -> LearnedState | None:
        """The latest state saved for the patient and the exercise, or None if there is none.

        Parameters
        ----------
        patient_id : str
            The patient's ID.
        exercise : str
            The key naming the exercise, as :meth:`save_learned` was given it.

        Returns
        -------
        LearnedState or None
            The latest saved (in the order of saving), its arrays bit for bit as saved; None
            when nothing was saved for them.
        """
        query = (
            sa.select(LearnedStateRow)
            .where(LearnedStateRow.patient_id == patient_id, LearnedStateRow.exercise == exercise)
            .order_by(LearnedStateRow.id.desc())  # the order of saving, whatever the clock did
            .limit(1)
        )
        with self._tx() as session:
            row = session.scalar(query)
            if row is None:
                return None
            return LearnedState(
                theta=_decode(row.theta),
                u_ff=_decode(row.u_ff),
                calibration=row.calibration,
                session_id=row.session_id,
                saved_at=row.saved_at,
                patient_id=row.patient_id,
                exercise=row.exercise,
                id=row.id,
            )


# --- patient IDs ------------------------------------------------------------------------------

_ID_RULE = f"1 to {PATIENT_ID_LENGTH} printable characters, no spaces at either end"


def _char(c: str) -> str:
    return f"U+{ord(c):04X} ({unicodedata.name(c, unicodedata.category(c))})"


def check_patient_id(patient_id: object) -> str:
    """``patient_id`` if it is a patient ID, else a one-line ``ValueError`` that says why.

    A patient ID is 1 to :data:`PATIENT_ID_LENGTH` characters, each printable
    (:meth:`str.isprintable`: no control characters such as a newline, no format characters such
    as the bidirectional overrides U+202E and U+2066-U+2069 or a zero-width space, no separator
    but the plain space), with no whitespace at either end: what a listing prints is then what
    the record holds, one line per patient. The message never shows the ID itself.

    Parameters
    ----------
    patient_id : object
        The ID to check.

    Returns
    -------
    str
        ``patient_id`` itself.

    Raises
    ------
    ValueError
        It is not a string, is empty or too long, holds a character that is not printable, or
        has whitespace at either end.
    """
    if not isinstance(patient_id, str):
        raise ValueError(f"patient ID: a string of {_ID_RULE}, not a {type(patient_id).__name__}")
    if not patient_id:
        raise ValueError(f"patient ID: empty; give {_ID_RULE}")
    if len(patient_id) > PATIENT_ID_LENGTH:
        raise ValueError(f"patient ID: {len(patient_id)} characters, longer than {PATIENT_ID_LENGTH}; give {_ID_RULE}")
    bad = next((i for i, c in enumerate(patient_id) if not c.isprintable()), None)
    if bad is not None:
        raise ValueError(f"patient ID: character {bad + 1} is {_char(patient_id[bad])}, not printable; give {_ID_RULE}")
    if patient_id != patient_id.strip():
        end = 1 if patient_id[0].isspace() else len(patient_id)
        raise ValueError(f"patient ID: character {end} is a space at its end; give {_ID_RULE}")
    return patient_id


def shown_patient_id(patient_id: str) -> str:
    """A patient ID as a listing prints it: as it is when it follows :func:`check_patient_id`'s
    rules, else escaped, so that an ID recorded by an older version cannot break a line or
    reorder what a terminal shows.

    Parameters
    ----------
    patient_id : str
        The ID as the record holds it.

    Returns
    -------
    str
        ``patient_id`` unchanged, or its :func:`ascii` form (quoted, escaped).
    """
    try:
        return check_patient_id(patient_id)
    except ValueError:
        return ascii(patient_id)


# --- who runs a session -----------------------------------------------------------------------


def _read(path: str) -> str | None:
    try:
        with open(path) as f:
            return f.read().strip()
    except OSError:
        return None


def _proc_stat(pid: int) -> tuple[str, str] | None:
    """A process's state letter and start time (clock ticks since boot) from ``/proc``, or None
    when it cannot be read (no such process, no ``/proc``, or not this user's to read)."""
    text = _read(f"/proc/{pid}/stat")
    if text is None or ")" not in text:
        return None
    fields = text.rsplit(")", 1)[1].split()  # the name in parentheses may hold spaces
    return (fields[0], fields[19]) if len(fields) > 19 else None


def _machine() -> dict[str, str | None]:
    """What makes two processes' IDs comparable: the same boot of the same kernel and the same
    process namespace (a container has its own)."""
    try:
        pid_ns = os.readlink("/proc/self/ns/pid")
    except OSError:
        pid_ns = None
    return {"boot": _read("/proc/sys/kernel/random/boot_id"), "pid_ns": pid_ns}


def _this_process() -> dict[str, Any]:
    stat = _proc_stat(os.getpid())
    return {"host": socket.gethostname(), "pid": os.getpid(), "start": stat[1] if stat else None, **_machine()}


def _holder_ended(holder: Mapping[str, Any] | None) -> bool:
    """Whether the process that holds a lease is known to have ended: only a process of this
    machine can be checked, and only evidence counts: no process of that ID, or its ``/proc``
    stat read, showing a zombie or a later start (the ID reused). A stat this user may not read
    (``/proc`` mounted ``hidepid``, another user's process) is not known: the lease decides."""
    if not holder or holder.get("start") is None or holder.get("boot") is None or holder.get("pid_ns") is None:
        return False
    if {"boot": holder["boot"], "pid_ns": holder["pid_ns"]} != _machine():
        return False
    try:
        pid = int(holder["pid"])
    except (TypeError, ValueError):
        return False
    if pid <= 0:  # 0 and negative IDs name process groups to os.kill
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    except OSError:  # PermissionError: it exists (another user's)
        pass
    stat = _proc_stat(pid)
    # a zombie (killed, not yet reaped by its parent), or the ID reused by a newer process
    return stat is not None and (stat[0] in ("Z", "X") or stat[1] != str(holder["start"]))


def _who(holder: Mapping[str, Any] | None) -> str:
    if not holder:
        return "an unknown process"
    return f"pid {holder.get('pid')} on {holder.get('host')}"

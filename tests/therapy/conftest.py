"""Fixtures for the patient record: a record URL on each backend, SQLite in a temporary
directory and PostgreSQL on a throwaway server.

The server is started once per test run when PostgreSQL's server binaries are installed
(``initdb``, ``pg_ctl``, ``postgres``: Debian's ``postgresql`` package puts them in
``/usr/lib/postgresql/VERSION/bin``), on a free TCP port of 127.0.0.1 with its socket and data
in a temporary directory, and stopped at the end; each test gets a database of its own on it.
PostgreSQL refuses to run as root, so as root the server runs as the ``postgres`` system user.
Without the binaries the PostgreSQL cases are skipped.
"""

from __future__ import annotations

import glob
import os
import pwd
import shlex
import shutil
import socket
import subprocess
import tempfile
import uuid
from dataclasses import dataclass
from pathlib import Path

import pytest

_PASSWORD = "s3cret-pw"  # the server checks it: the tests see that it never shows
_BINARIES = ("initdb", "pg_ctl", "postgres")


def _server_bindir() -> Path | None:
    """The directory of the newest installed PostgreSQL server, or one on PATH."""
    candidates = sorted(
        (Path(p) for p in glob.glob("/usr/lib/postgresql/*/bin")),
        key=lambda p: int(p.parent.name) if p.parent.name.isdigit() else 0,
        reverse=True,
    )
    on_path = shutil.which("pg_ctl")
    if on_path:
        candidates.append(Path(os.path.realpath(on_path)).parent)
    for bindir in candidates:
        if all((bindir / name).is_file() for name in _BINARIES):
            return bindir
    return None


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@dataclass
class PostgresServer:
    """A running throwaway server: ``url(database)`` to reach it, ``new_database()`` for a test."""

    port: int
    user: str = "postgres"
    password: str = _PASSWORD

    def url(self, database: str = "postgres", password: str | None = None) -> str:
        return f"postgresql://{self.user}:{password or self.password}@127.0.0.1:{self.port}/{database}"

    def _admin(self, sql: str) -> None:
        import psycopg

        with psycopg.connect(self.url(), autocommit=True) as connection:
            connection.execute(sql)

    def new_database(self) -> str:
        name = f"record_{uuid.uuid4().hex[:12]}"
        self._admin(f'CREATE DATABASE "{name}"')
        return name

    def drop_database(self, name: str) -> None:
        self._admin(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')


@pytest.fixture(scope="session")
def postgres_server():
    """A PostgreSQL server for the test run (skips when the server binaries are absent)."""
    bindir = _server_bindir()
    if bindir is None:
        pytest.skip("PostgreSQL server binaries (initdb, pg_ctl, postgres) not found: apt-get install postgresql")
    pytest.importorskip("psycopg")
    as_user: list[str] = []
    owner = None
    if os.geteuid() == 0:
        try:
            owner = pwd.getpwnam("postgres")
        except KeyError:
            pytest.skip("running as root and there is no postgres system user to run the server as")
        runuser = shutil.which("runuser")
        as_user = [runuser, "-u", "postgres", "--"] if runuser else ["su", "postgres", "-s", "/bin/sh", "-c"]
    # not under pytest's tmp_path: its parents are private to root, and the server user must reach it
    root = Path(tempfile.mkdtemp(prefix="rehab_ilc-pg-"))
    data, sockets, log, pwfile = root / "data", root / "sockets", root / "server.log", root / "pwfile"
    sockets.mkdir()
    pwfile.write_text(_PASSWORD + "\n")
    if owner is not None:
        for path in (root, sockets, pwfile):
            os.chown(path, owner.pw_uid, owner.pw_gid)

    def run(*args: str) -> subprocess.CompletedProcess[str]:
        command = [*as_user, shlex.join(args)] if as_user[:1] == ["su"] else [*as_user, *args]
        return subprocess.run(command, capture_output=True, text=True, timeout=120, cwd=root)

    done = run(
        str(bindir / "initdb"),
        "-D",
        str(data),
        "-U",
        "postgres",
        f"--pwfile={pwfile}",
        "--auth-local=trust",
        "--auth-host=scram-sha-256",  # over TCP the password counts
        "-E",
        "UTF8",
        "--locale=C",
    )
    if done.returncode:
        shutil.rmtree(root, ignore_errors=True)
        pytest.fail(f"initdb failed:\n{done.stdout}\n{done.stderr}")
    server = None
    for _ in range(3):  # a free port may be taken between asking and binding it
        port = _free_port()
        options = (
            f"-c listen_addresses=127.0.0.1 -c port={port} -c unix_socket_directories={sockets}"
            " -c fsync=off -c synchronous_commit=off -c full_page_writes=off"  # a throwaway: speed over durability
        )
        done = run(str(bindir / "pg_ctl"), "-D", str(data), "-l", str(log), "-w", "-t", "60", "-o", options, "start")
        if done.returncode == 0:
            server = PostgresServer(port=port)
            break
    if server is None:
        text = log.read_text() if log.exists() else ""
        shutil.rmtree(root, ignore_errors=True)
        pytest.fail(f"pg_ctl start failed:\n{done.stdout}\n{done.stderr}\n{text}")
    try:
        yield server
    finally:
        run(str(bindir / "pg_ctl"), "-D", str(data), "-m", "fast", "-w", "stop")
        shutil.rmtree(root, ignore_errors=True)


@pytest.fixture(params=["sqlite", "postgresql"])
def backend(request) -> str:
    """The backend a test runs on."""
    return str(request.param)


@pytest.fixture
def db_url(backend, request, tmp_path):
    """A new, empty record's ``--db`` value on the backend: an SQLite path or a PostgreSQL URL."""
    if backend == "sqlite":
        yield str(tmp_path / "record.sqlite")
        return
    server: PostgresServer = request.getfixturevalue("postgres_server")
    name = server.new_database()
    try:
        yield server.url(name)
    finally:
        server.drop_database(name)

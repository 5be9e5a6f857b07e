"""The link's security: the rig's secret, the handshake that opens a session, and what the two
sides must agree on before anything moves.

**The secret.** ``rehab-ilc rig serve`` creates 32 random bytes in a key file readable by its
owner alone (mode 0600) in a runtime directory of the user's (``$XDG_RUNTIME_DIR/rehab_ilc``,
else ``/tmp/rehab_ilc-<uid>``, mode 0700), named after the port (``rig-47800.key``), and
removes it when it stops. ``--key-file PATH`` (or the environment variable
``REHAB_ILC_RIG_KEY_FILE``) names another file; ``rig serve`` creates it if it does not exist
and keeps it. The controller (``rig run``, ``rig reset``, ``rig shutdown``) reads the same
file. Keys never travel on a command line or over the link. A key file that others can read,
or that another user owns, is refused.

**The handshake** (challenge-response with nonces, as authenticated UDP protocols do it):

1. client -> rig: HELLO (purpose, a fresh 16-byte nonce ``Nc``, the client's
   :class:`~rehab_ilc.realtime.packets.Description`), tagged with the secret ``K``;
2. rig -> client: WELCOME (``Nc``, a fresh nonce ``Nr``, the rig's description, the session
   id in the header), tagged with ``K``; or REFUSE (``Nc``, why) when another controller
   holds the rig or the descriptions differ;
3. both derive the session key ``Ks = HMAC(K, "rehab_ilc session" | Nc | Nr | id)``; every
   packet of the session is tagged with ``Ks`` and numbered from 0 by its sender.

A HELLO replayed by a stranger gets a WELCOME it cannot use (it cannot derive ``Ks``), and the
rig binds itself to the client's address only when the first command tagged with ``Ks``
arrives from it. From then on packets of another address, of another session, with a wrong
tag, or not newer than the last accepted one are dropped and counted, and never change the
peer. HELLOs older than :data:`HELLO_MAX_AGE` are dropped; so is one whose nonce was seen
before, unless it is the same client asking again (from the HELLO's address, before the
session it opened has started): a lost WELCOME is resent, the same bytes again.

**Two ports.** Handshakes, admin exchanges (``rig reset``, ``rig shutdown``) and the public
e-stop use the rig's port ``P`` (the one in ``udp://127.0.0.1:P``); a session's commands and
sensor packets use the session port ``P + 1`` (:func:`session_port`), whose socket each side
connects to the other's address once the WELCOME is out, so that the kernel delivers nothing
from anyone else to it. A flood at ``P`` then never reaches the session's queue.
"""

from __future__ import annotations

import hashlib
import hmac
import json
import os
import socket
import stat
import tempfile
from pathlib import Path

from . import packets

KEY_ENV = "REHAB_ILC_RIG_KEY_FILE"
KEY_SIZE = 32
HELLO_MAX_AGE = 5.0  # s: a HELLO stamped longer ago (or ahead) on the machine's monotonic clock is stale


def session_port(port: int) -> int:
    """The rig's session port: its handshake port + 1.

    Parameters
    ----------
    port : int
        The rig's handshake port ``P``.

    Returns
    -------
    int
        ``P + 1``.
    """
    return port + 1


def bind_ports(port: int, rcvbuf: tuple[int, int] = (1 << 16, 1 << 20)) -> tuple[socket.socket, socket.socket]:
    """The rig's two non-blocking sockets on 127.0.0.1: the handshake port ``port`` and the
    session port ``port + 1``.

    Parameters
    ----------
    port : int
        The handshake port (0..65534); 0 takes a free pair.
    rcvbuf : tuple of int, optional
        The receive buffers (bytes) of the handshake and the session socket: a short queue at
        the handshake port, so that what waits there under a flood is not old by the time it
        is read.

    Returns
    -------
    tuple of socket.socket
        ``(handshake socket, session socket)``, bound, non-blocking.

    Raises
    ------
    ValueError
        A port without a successor (outside 0..65534).
    OSError
        Either port is taken (or, for ``port`` 0, no free pair was found).
    """
    if not 0 <= port <= 65534:
        raise ValueError(f"--port: must be in 0..65534 (a session uses PORT + 1), got {port}")
    for _ in range(100 if port == 0 else 1):
        pair = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM), socket.socket(socket.AF_INET, socket.SOCK_DGRAM)]
        try:
            pair[0].bind(("127.0.0.1", port))
            p = pair[0].getsockname()[1]
            if p == 65535:
                raise OSError(f"port {p} has no successor")
            pair[1].bind(("127.0.0.1", p + 1))
        except OSError:
            for s in pair:
                s.close()
            if port:
                raise
            continue
        for s, size in zip(pair, rcvbuf, strict=True):
            s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, size)
            s.setblocking(False)
        return pair[0], pair[1]
    raise OSError("no free pair of ports P, P + 1 on 127.0.0.1")


class KeyFileError(PermissionError):
    """The rig's key file cannot be used (missing, readable by others, of the wrong size)."""


def runtime_dir() -> Path:
    """The user's private directory for key files (created mode 0700; refused if another user
    owns it or others may enter it: someone could otherwise plant a key there).

    Returns
    -------
    pathlib.Path
        ``$XDG_RUNTIME_DIR/rehab_ilc`` when that runtime directory exists, else
        ``rehab_ilc-<uid>`` in the temporary directory.

    Raises
    ------
    KeyFileError
        The directory is not a directory of this user with mode 0700.
    """
    base = os.environ.get("XDG_RUNTIME_DIR")
    d = (
        Path(base) / "rehab_ilc"
        if base and Path(base).is_dir()
        else Path(tempfile.gettempdir()) / f"rehab_ilc-{os.getuid()}"
    )
    d.mkdir(mode=0o700, exist_ok=True)
    st = d.lstat()
    if not stat.S_ISDIR(st.st_mode) or st.st_uid != os.getuid() or st.st_mode & 0o077:
        raise KeyFileError(
            f"{d}: the key directory must be a directory of this user with mode 0700 "
            f"(found mode {stat.S_IMODE(st.st_mode):04o}, owner uid {st.st_uid})"
        )
    return d


def default_key_path(port: int) -> Path:
    return runtime_dir() / f"rig-{port}.key"


def key_path(port: int, given: str | os.PathLike | None = None) -> Path:
    """Where the key of the rig on ``port`` is: ``given``, else ``$REHAB_ILC_RIG_KEY_FILE``,
    else :func:`default_key_path`.

    Parameters
    ----------
    port : int
        The rig's handshake port (names the default key file, ``rig-<port>.key``).
    given : path-like, optional
        A key file named by the user (``--key-file``).

    Returns
    -------
    pathlib.Path
        The key file's path (not checked: :func:`load_key` does).
    """
    if given is not None:
        return Path(given)
    env = os.environ.get(KEY_ENV)
    return Path(env) if env else default_key_path(port)


def create_key(path: Path) -> bytes:
    """A new random secret in ``path`` (mode 0600, written whole or not at all).

    Parameters
    ----------
    path : pathlib.Path
        The key file, replaced if it exists; its directory is created if missing.

    Returns
    -------
    bytes
        The secret, :data:`KEY_SIZE` random bytes.
    """
    key = os.urandom(KEY_SIZE)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".key-")  # mkstemp creates it 0600
    try:
        os.write(fd, key)
        os.fsync(fd)
    finally:
        os.close(fd)
    os.replace(tmp, path)
    return key


def load_key(path: Path) -> bytes:
    """The secret in ``path``; refused unless it is a regular file of this user that nobody
    else can read or write, holding exactly :data:`KEY_SIZE` bytes.

    Parameters
    ----------
    path : pathlib.Path
        The key file (a symbolic link is not followed).

    Returns
    -------
    bytes
        The secret.

    Raises
    ------
    KeyFileError
        The file is missing or cannot be opened, is not a regular file of this user with mode
        0600, or is of the wrong size.
    """
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0))
    except FileNotFoundError:
        raise KeyFileError(
            f"{path}: no key file (start the rig with `rehab-ilc rig serve`, which creates it, or "
            f"give its key with --key-file or ${KEY_ENV})"
        ) from None
    except OSError as err:
        raise KeyFileError(f"{path}: cannot open the key file: {err.strerror}") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode) or st.st_uid != os.getuid() or st.st_mode & 0o077:
            raise KeyFileError(
                f"{path}: the key file must be a regular file of this user with mode 0600 "
                f"(found mode {stat.S_IMODE(st.st_mode):04o}, owner uid {st.st_uid})"
            )
        key = os.read(fd, KEY_SIZE + 1)
    finally:
        os.close(fd)
    if len(key) != KEY_SIZE:
        raise KeyFileError(f"{path}: a key file holds {KEY_SIZE} bytes, this one {len(key)}")
    return key


def session_key(key: bytes, client_nonce: bytes, rig_nonce: bytes, session: int) -> bytes:
    return hmac.digest(key, b"rehab_ilc session" + client_nonce + rig_nonce + session.to_bytes(4, "little"), "sha256")


def _section_hash(section) -> bytes:
    text = json.dumps(section.model_dump(mode="json"), sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).digest()[:8]


def describe(cfg) -> packets.Description:
    """What a configuration says the arm is: actuator, patient, control period, and hashes of
    the arm, actuator, patient and contact parameters.

    Parameters
    ----------
    cfg : Config
        The configuration.

    Returns
    -------
    Description
        What the handshake compares (8-byte SHA-256 prefixes of each section's JSON).
    """
    return packets.Description(
        packets.ACTUATORS.index(cfg.actuator.kind),
        int(cfg.patient.enabled),
        float(cfg.simulation.dt),
        _section_hash(cfg.arm),
        _section_hash(cfg.actuator),
        _section_hash(cfg.patient),
        _section_hash(cfg.contact),
    )


def differences(rig: packets.Description, controller: packets.Description) -> list[str]:
    """The fields in which two descriptions differ, each as ``name (rig X, controller Y)``.

    Parameters
    ----------
    rig : Description
        The rig's description.
    controller : Description
        The controller's description.

    Returns
    -------
    list of str
        One entry per difference (empty: they agree): ``actuator.kind``, ``patient.enabled`` and
        ``simulation.dt`` as ``name (rig X, controller Y)``; a parameter section whose hashes
        differ as ``[section] parameters (their hashes differ)``. The actuator's parameters are
        compared only for the same actuator kind, the patient's and the contact's only when both
        have a patient.
    """
    out = []
    if rig.actuator != controller.actuator:
        name = lambda i: packets.ACTUATORS[i] if 0 <= i < len(packets.ACTUATORS) else str(i)
        out.append(f"actuator.kind (rig {name(rig.actuator)!r}, controller {name(controller.actuator)!r})")
    if rig.patient != controller.patient:
        out.append(f"patient.enabled (rig {bool(rig.patient)}, controller {bool(controller.patient)})")
    if abs(rig.dt - controller.dt) > 1e-12:
        out.append(f"simulation.dt (rig {rig.dt:g} s, controller {controller.dt:g} s)")
    sections = [("arm", rig.arm, controller.arm)]
    if rig.actuator == controller.actuator:  # a different kind is named above already
        sections.append(("actuator", rig.actuator_params, controller.actuator_params))
    if rig.patient and controller.patient:  # without a patient its parameters are not used
        sections += [
            ("patient", rig.patient_params, controller.patient_params),
            ("contact", rig.contact_params, controller.contact_params),
        ]
    for section, a, b in sections:
        if a != b:
            out.append(f"[{section}] parameters (their hashes differ)")
    return out

"""Who may talk to the bus: the endpoint policy, CURVE keys and the ZAP authenticator.

Policy (docs/protocol.md, "Security"):

* ``ipc://``, ``inproc://`` and TCP on a loopback address (127.0.0.0/8, ``localhost``, ``[::1]``)
  are local and need nothing.
* Any other TCP address (``*``, ``0.0.0.0``, a LAN address, an interface name) needs CURVE:
  a binding socket is a CURVE server that accepts only client public keys found in an authorized
  keys directory; a connecting socket is a CURVE client that knows the server's public key. Or the
  caller opts out explicitly with ``insecure=True``, which logs a warning.
* Other transports (pgm, udp, ws, ...) are refused.

Once a process is given a key pair, every socket it opens uses CURVE, local ones included, so a
secured bus has no unsecured side door. Key files are pyzmq's ``zmq.auth`` certificate format;
secret key files are created 0600 and refused when group or others may read them.
"""

from __future__ import annotations

import ipaddress
import logging
import os
import stat
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import zmq
import zmq.auth.certs
from zmq.utils import z85

from livemocap.errors import SecurityError

__all__ = [
    "BusSecurity",
    "CurveAuthenticator",
    "Endpoint",
    "apply_curve",
    "authenticator_for",
    "check_endpoint",
    "generate_keypair",
    "load_authorized_keys",
    "load_public_key",
    "load_secret_key",
    "parse_endpoint",
]

log = logging.getLogger(__name__)

_TRANSPORTS = ("tcp", "ipc", "inproc")


@dataclass(frozen=True)
class Endpoint:
    """A parsed ZeroMQ endpoint.

    Attributes:
        text: the endpoint as given.
        transport: "tcp", "ipc" or "inproc".
        host: TCP host or interface (without IPv6 brackets); "" for ipc/inproc.
        port: TCP port text ("*" for any); "" for ipc/inproc.
        local: True if only this machine can reach it.
    """

    text: str
    transport: str
    host: str
    port: str
    local: bool


def _is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def parse_endpoint(endpoint: str) -> Endpoint:
    """Parse ``endpoint`` ("tcp://host:port", "ipc://path", "inproc://name").

    Raises:
        SecurityError: unknown transport or malformed address.
    """
    transport, sep, address = endpoint.partition("://")
    if not sep or not address:
        raise SecurityError(f"endpoint {endpoint!r} is not TRANSPORT://ADDRESS")
    if transport not in _TRANSPORTS:
        raise SecurityError(
            f"endpoint {endpoint!r}: transport {transport!r} is not supported "
            f"(use one of {', '.join(_TRANSPORTS)})"
        )
    if transport != "tcp":
        return Endpoint(endpoint, transport, "", "", True)
    # "tcp://source;destination:port" names a source interface for connect: the destination is
    # what decides who is reached.
    address = address.rsplit(";", 1)[-1]
    host, colon, port = address.rpartition(":")
    if not colon or not host or not port:
        raise SecurityError(f"endpoint {endpoint!r} is not tcp://HOST:PORT")
    if not (port == "*" or (port.isdigit() and 0 < int(port) < 65536)):
        raise SecurityError(f"endpoint {endpoint!r}: port must be 1-65535 or '*'")
    if host.startswith("[") and host.endswith("]"):
        host = host[1:-1]
    return Endpoint(endpoint, transport, host, port, _is_loopback(host))


@dataclass(frozen=True)
class BusSecurity:
    """Security settings of one process on the bus.

    Attributes:
        secret_key: this process's CURVE secret key file (``NAME.key_secret`` from
            ``livemocap keys``). When set, every socket of the process uses CURVE.
        server_key: public key file of the server this process connects to (needed to connect
            with CURVE).
        authorized_keys: directory of client public key files (``*.key``) allowed to connect
            (needed to bind with CURVE).
        insecure: allow non-local endpoints without CURVE (logs a warning).
    """

    secret_key: Path | None = None
    server_key: Path | None = None
    authorized_keys: Path | None = None
    insecure: bool = False

    @property
    def curve(self) -> bool:
        """Whether sockets use CURVE."""
        return self.secret_key is not None


def check_endpoint(endpoint: str, *, bind: bool, security: BusSecurity) -> Endpoint:
    """Apply the endpoint policy; returns the parsed endpoint.

    Raises:
        SecurityError: the endpoint is not local, CURVE is not configured and ``insecure`` is
            not set; or CURVE is configured but a key needed for this direction is missing.
    """
    ep = parse_endpoint(endpoint)
    verb = "bind" if bind else "connect"
    if security.curve:
        if bind and security.authorized_keys is None:
            raise SecurityError(
                f"cannot {verb} {endpoint} with CURVE: no authorized keys directory "
                "(--authorized-keys DIR of client *.key files)"
            )
        if not bind and security.server_key is None:
            raise SecurityError(
                f"cannot {verb} {endpoint} with CURVE: the server's public key is not given "
                "(--server-key FILE.key)"
            )
        return ep
    if ep.local:
        return ep
    if security.insecure:
        log.warning(
            "INSECURE: %s %s without CURVE: anyone who can reach it can read and inject "
            "bus traffic",
            verb,
            endpoint,
        )
        return ep
    raise SecurityError(
        f"refusing to {verb} non-local endpoint {endpoint} without CURVE keys: give "
        "--secret-key (and --authorized-keys to bind, --server-key to connect; make keys with "
        "'livemocap keys'), use 127.0.0.1 or ipc://, or pass --insecure"
    )


# --------------------------------------------------------------------------------------------
# Key files

_SECRET_BANNER = (
    "#   ****  Generated on {now} by livemocap keys  ****\n"
    "#   ZeroMQ CURVE **Secret** Certificate\n"
    "#   DO NOT PROVIDE THIS FILE TO OTHER USERS nor change its permissions.\n\n"
)
_PUBLIC_BANNER = (
    "#   ****  Generated on {now} by livemocap keys  ****\n"
    "#   ZeroMQ CURVE Public Certificate\n"
    "#   Give this file to the peers that must accept this key.\n\n"
)


def _z85_key(key: bytes | None, path: Path, what: str) -> bytes:
    if key is None or len(key) != 40:
        raise SecurityError(f"{path}: no valid {what} (40 Z85 characters) in the key file")
    try:
        raw = z85.decode(key)
    except (ValueError, KeyError, TypeError):
        raise SecurityError(f"{path}: the {what} is not valid Z85 text") from None
    if len(raw) != 32:
        raise SecurityError(f"{path}: the {what} does not decode to 32 bytes")
    return key


def _key_name_ok(name: str) -> bool:
    return bool(name) and all(c.isalnum() or c in "-_." for c in name) and not name.startswith(".")


def generate_keypair(directory: Path, name: str, *, overwrite: bool = False) -> tuple[Path, Path]:
    """Create ``DIR/NAME.key`` (public, 0644) and ``DIR/NAME.key_secret`` (secret, 0600).

    The directory is created 0700 if absent. Files are in pyzmq's ``zmq.auth`` format.

    Returns:
        (public key path, secret key path).

    Raises:
        SecurityError: bad name, existing files without ``overwrite``, or an OS error.
    """
    if not _key_name_ok(name):
        raise SecurityError(f"key name {name!r} must be letters, digits, '-', '_' or '.'")
    public, secret = zmq.curve_keypair()
    directory = Path(directory)
    pub_path = directory / f"{name}.key"
    sec_path = directory / f"{name}.key_secret"
    import datetime

    now = datetime.datetime.now().isoformat(timespec="seconds")
    try:
        directory.mkdir(mode=0o700, parents=True, exist_ok=True)
        flags = os.O_WRONLY | os.O_CREAT | (os.O_TRUNC if overwrite else os.O_EXCL)
        # Created 0600 from the start, never briefly readable by others.
        fd = os.open(sec_path, flags, 0o600)
        with os.fdopen(fd, "w", encoding="ascii") as f:
            os.fchmod(f.fileno(), 0o600)
            f.write(_SECRET_BANNER.format(now=now))
            f.write("metadata\ncurve\n")
            f.write(f'    public-key = "{public.decode("ascii")}"\n')
            f.write(f'    secret-key = "{secret.decode("ascii")}"\n')
        fd = os.open(pub_path, flags, 0o644)
        with os.fdopen(fd, "w", encoding="ascii") as f:
            f.write(_PUBLIC_BANNER.format(now=now))
            f.write("metadata\ncurve\n")
            f.write(f'    public-key = "{public.decode("ascii")}"\n')
    except FileExistsError as exc:
        raise SecurityError(f"{exc.filename}: already exists (use --force to replace)") from None
    except OSError as exc:
        raise SecurityError(f"cannot write key files in {directory}: {exc}") from None
    return pub_path, sec_path


def load_secret_key(path: Path) -> tuple[bytes, bytes]:
    """Load (public, secret) Z85 keys from a secret key file, refusing unsafe permissions.

    Raises:
        SecurityError: missing file, group/other access bits set, or no valid keys.
    """
    path = Path(path)
    try:
        st = path.stat()
    except OSError as exc:
        raise SecurityError(f"{path}: cannot read secret key file: {exc.strerror}") from None
    if not stat.S_ISREG(st.st_mode):
        raise SecurityError(f"{path}: secret key is not a regular file")
    if st.st_mode & 0o077:
        raise SecurityError(
            f"{path}: secret key file is accessible by group or others "
            f"(mode {stat.S_IMODE(st.st_mode):04o}); run: chmod 600 {path}"
        )
    try:
        public, secret = zmq.auth.certs.load_certificate(path)
    except (OSError, ValueError) as exc:
        raise SecurityError(f"{path}: not a CURVE key file: {exc}") from None
    return _z85_key(public, path, "public key"), _z85_key(secret, path, "secret key")


def load_public_key(path: Path) -> bytes:
    """Load the Z85 public key from a public (or secret) key file.

    Raises:
        SecurityError: missing file or no valid public key.
    """
    path = Path(path)
    try:
        public, _ = zmq.auth.certs.load_certificate(path)
    except (OSError, ValueError) as exc:
        raise SecurityError(f"{path}: cannot read public key: {exc}") from None
    return _z85_key(public, path, "public key")


def load_authorized_keys(directory: Path) -> frozenset[bytes]:
    """Public keys of every ``*.key`` file in ``directory``.

    Raises:
        SecurityError: not a directory, writable by others, empty, or a bad key file.
    """
    directory = Path(directory)
    try:
        st = directory.stat()
    except OSError as exc:
        raise SecurityError(f"{directory}: cannot read authorized keys: {exc.strerror}") from None
    if not stat.S_ISDIR(st.st_mode):
        raise SecurityError(f"{directory}: authorized keys must be a directory of *.key files")
    if st.st_mode & 0o002:
        raise SecurityError(
            f"{directory}: authorized keys directory is writable by everyone; anyone could add "
            f"a key (chmod o-w {directory})"
        )
    keys = frozenset(load_public_key(p) for p in sorted(directory.glob("*.key")))
    if not keys:
        raise SecurityError(f"{directory}: no *.key public key files: nobody could connect")
    return keys


class _KeyCheck:
    """ZAP credentials callback: accept exactly the authorized public keys, count refusals."""

    def __init__(self, keys: frozenset[bytes]) -> None:
        self.keys = keys
        self.refused = 0
        self._lock = threading.Lock()

    def callback(self, domain: str, key: bytes) -> bool:
        if key in self.keys:
            return True
        with self._lock:
            self.refused += 1
        log.warning("refused a CURVE client with an unknown public key %s", key[:8].decode())
        return False


class CurveAuthenticator:
    """A ZAP handler for one ZeroMQ context that admits only authorized CURVE client keys.

    Start it before binding CURVE server sockets in the context; stop it before terminating
    the context.
    """

    def __init__(self, context: zmq.Context[Any], authorized_keys: Path) -> None:
        # Imported here: zmq.auth.thread pulls in asyncio, a tenth of a second at every start
        # of every process, though only a CURVE server needs it.
        from zmq.auth.thread import ThreadAuthenticator

        self._check = _KeyCheck(load_authorized_keys(authorized_keys))
        self._auth = ThreadAuthenticator(context, log=logging.getLogger(__name__ + ".zap"))
        self._auth.start()
        self._auth.configure_curve_callback(domain="*", credentials_provider=self._check)

    @property
    def refused(self) -> int:
        """Handshakes refused for an unknown key so far."""
        return self._check.refused

    def stop(self) -> None:
        """Stop the ZAP thread."""
        self._auth.stop()


def apply_curve(sock: zmq.Socket[Any], *, bind: bool, security: BusSecurity) -> None:
    """Make ``sock`` a CURVE server (``bind``) or client, if ``security`` has keys."""
    if security.secret_key is None:
        return
    public, secret = load_secret_key(security.secret_key)
    sock.curve_publickey = public
    sock.curve_secretkey = secret
    if bind:
        sock.curve_server = True
    else:
        if security.server_key is None:
            raise SecurityError("connecting with CURVE needs the server's public key file")
        sock.curve_serverkey = load_public_key(security.server_key)


def authenticator_for(
    context: zmq.Context[Any], *, bind: bool, security: BusSecurity
) -> CurveAuthenticator | None:
    """Start the ZAP authenticator a binding CURVE socket in ``context`` needs (else None).

    Raises:
        SecurityError: CURVE is configured for binding but no authorized keys directory.
    """
    if not (bind and security.curve):
        return None
    if security.authorized_keys is None:
        raise SecurityError(
            "binding with CURVE needs an authorized keys directory (--authorized-keys DIR)"
        )
    return CurveAuthenticator(context, security.authorized_keys)

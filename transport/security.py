"""CURVE keys, the ZAP allow-list and the rules for where a socket may listen: one module that
the parameter server, its stats socket, the planner service and all their clients share.

## Keys
``pi-a3c keys generate DIR`` (``generate_keys``) writes::

    DIR/server.key                 the server's public key: every client needs it
    DIR/server.key_secret          the server's key pair: the server, stats and planner only
    DIR/clients/NAME.key           a client's public key: the allow-list is this folder
    DIR/clients/NAME.key_secret    that client's key pair: copy it to the host that runs it

Files are ZeroMQ's certificate format (``zmq.auth``: Z85 text, readable by any ZeroMQ
binding); secret files are mode 0600.

## Roles
Each client key has a role, written in its certificate's ``metadata`` section
(``role = "worker"`` or ``role = "stats"``; ``pi-a3c keys generate DIR --client NAME
--role stats``), so that the role travels with the public key and cannot be separated from
it. A ``worker`` key may use every socket; a ``stats`` key only the stats socket, which is
read-only: its handshake on the training socket (or the planner's) is refused. A key file
written before roles existed has no role line and counts as ``worker``. The ZAP handler
names the accepted key in ZeroMQ's ``User-Id`` (the key's file name), so a server can see
which key sent each message (the parameter server binds a worker id to the first key that
uses it). A listening side loads ``ServerKeys`` (its secret key
and every ``clients/*.key``), a connecting side ``ClientKeys`` (``server.key`` and its own
pair, by name). The planner service may use the same folder as the parameter server or one
of its own.

## Allow-list (ZAP)
ZeroMQ asks a ZAP handler (ZeroMQ RFC 27: a REP socket at ``inproc://zeromq.zap.01`` in the
socket's context) whether to accept each CURVE handshake. ``ZapHandler`` is that handler, one
per context, in a daemon thread: each listening socket registers its own domain with its
allow-list and gets an ``AuthCounters``, where accepted and refused handshakes are counted
(the server shows them in its stats). The allow-list is the ``clients/`` folder as it is at
each handshake (``AllowList``): adding or deleting a ``.key`` needs no restart. A client
whose public key is not in the list is refused at the handshake: it never gets a message
through, and it learns so on its own socket (``HANDSHAKE_FAILED_AUTH``, which ``AuthWatch``
turns into a clear message). Handshakes without CURVE on sockets that registered no domain
(the planner pool's private backend, a loopback server without keys in the same process)
are let through untouched.

## Where a socket may listen
``check_bind``: an endpoint that other hosts can reach (anything but loopback, ``ipc://`` and
``inproc://``) without keys is refused unless ``insecure`` is given, and then one warning line
is logged. The local ``train`` and the tests stay on loopback without keys.
"""
from __future__ import annotations

import ipaddress
import logging
import os
import re
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import zmq
import zmq.auth
import zmq.utils.z85

log = logging.getLogger("pi_a3c.security")

ZAP_ENDPOINT = "inproc://zeromq.zap.01"
SERVER_NAME = "server"
CLIENTS_DIR = "clients"
DEFAULT_CLIENTS = ("client",)
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")
# Distinct refused keys remembered per domain (for the stats; beyond this only counted).
_MAX_REFUSED_KEYS = 16
ROLE_WORKER = "worker"
ROLE_STATS = "stats"
KEY_ROLES = (ROLE_WORKER, ROLE_STATS)
"""What a client key may do: ``worker`` every socket, ``stats`` the read-only stats socket."""
WORKER_ONLY = frozenset({ROLE_WORKER})
ANY_ROLE = frozenset(KEY_ROLES)
_ROLE_LINE = re.compile(r'^\s+role\s*=\s*"([^"]*)"\s*$')


class KeysError(ValueError):
    """A key folder that is missing, incomplete or unreadable; the message says which file."""


# ---------------------------------------------------------------------------------------------
# Key files
# ---------------------------------------------------------------------------------------------


def generate_keys(directory: str | os.PathLike, clients: tuple[str, ...] = DEFAULT_CLIENTS,
                  overwrite: bool = False, role: str = ROLE_WORKER) -> dict[str, Path]:
    """Write a server key pair and one key pair per client name, of ``role``, into
    ``directory`` (see the module doc); returns the paths written by name. An existing server
    key is kept unless ``overwrite`` (a new one would lock every deployed client out);
    existing client keys are kept as well (with their roles), so the command can add clients
    later."""
    if role not in KEY_ROLES:
        raise KeysError(f"key role {role!r} is not one of {', '.join(KEY_ROLES)}")
    root = Path(directory)
    for name in clients:
        if not _NAME.match(name) or name == SERVER_NAME:
            raise KeysError(f"client name {name!r} must be 1-64 letters, digits, '.', '_' or "
                            f"'-' (and not {SERVER_NAME!r})")
    (root / CLIENTS_DIR).mkdir(parents=True, exist_ok=True)
    os.chmod(root, 0o700)
    written: dict[str, Path] = {}
    targets = [(SERVER_NAME, root)] + [(name, root / CLIENTS_DIR) for name in clients]
    for name, folder in targets:
        public = folder / f"{name}.key"
        if public.exists() and not overwrite:
            continue
        public_path, secret_path = zmq.auth.create_certificates(folder, name)
        os.chmod(secret_path, 0o600)
        if folder != root:
            for path in (public_path, secret_path):
                _write_role(Path(path), role)
        written[name] = Path(public_path)
    return written


def _write_role(path: Path, role: str) -> None:
    """Put ``role = "ROLE"`` in a certificate's metadata section (ZPL: children indented)."""
    lines = path.read_text().splitlines()
    if "metadata" in lines:
        at = lines.index("metadata") + 1
    else:
        lines.append("metadata")
        at = len(lines)
    lines.insert(at, f'    role = "{role}"')
    mode = os.stat(path).st_mode & 0o777
    path.write_text("\n".join(lines) + "\n")
    os.chmod(path, mode)


def key_role(path: Path) -> str:
    """The role written in a client certificate (``worker`` when it has none: a key made
    before roles); KeysError for a role this version does not know."""
    try:
        text = path.read_text()
    except OSError as exc:
        raise KeysError(f"cannot read the key {path}: {exc}") from None
    section = None
    for line in text.splitlines():
        if line and not line[0].isspace():
            section = line.strip()
            continue
        match = _ROLE_LINE.match(line)
        if section == "metadata" and match:
            role = match.group(1)
            if role not in KEY_ROLES:
                raise KeysError(f"{path} has role {role!r}, not one of {', '.join(KEY_ROLES)}")
            return role
    return ROLE_WORKER


def _load_public(path: Path) -> bytes:
    try:
        public, _ = zmq.auth.load_certificate(path)
    except (OSError, ValueError) as exc:
        raise KeysError(f"cannot read the public key {path}: {exc}") from None
    if not public or len(public) != 40:
        raise KeysError(f"{path} holds no CURVE public key")
    return public


def _load_pair(path: Path) -> tuple[bytes, bytes]:
    try:
        public, secret = zmq.auth.load_certificate(path)
    except (OSError, ValueError) as exc:
        raise KeysError(f"cannot read the key pair {path}: {exc}") from None
    if not secret:
        raise KeysError(f"{path} holds no secret key (a .key_secret file is needed)")
    if os.stat(path).st_mode & 0o077:
        log.warning("secret key file %s is readable by other users (chmod 600 it)", path)
    return public, secret


@dataclass(frozen=True)
class ServerKeys:
    """What a listening socket needs: its key pair and the client public keys it accepts."""

    public: bytes
    secret: bytes
    allowed: frozenset[bytes]
    directory: Path
    clients: Mapping[bytes, tuple[str, str]] = field(default_factory=dict, compare=False)
    """Each allowed public key (Z85) -> (its name in ``clients/``, its role)."""

    def __repr__(self) -> str:  # never print a secret key
        return f"ServerKeys({self.directory}, {len(self.allowed)} allowed clients)"


@dataclass(frozen=True)
class ClientKeys:
    """What a connecting socket needs: the server's public key and its own key pair."""

    server_public: bytes
    public: bytes
    secret: bytes
    name: str
    directory: Path

    def __repr__(self) -> str:
        return f"ClientKeys({self.directory}, {self.name!r})"


def load_server_keys(directory: str | os.PathLike) -> ServerKeys:
    """The server pair of ``directory`` and its allow-list (every ``clients/*.key``)."""
    root = Path(directory)
    public, secret = _load_pair(root / f"{SERVER_NAME}.key_secret")
    folder = root / CLIENTS_DIR
    clients = {_load_public(p): (p.stem, key_role(p)) for p in sorted(folder.glob("*.key"))} \
        if folder.is_dir() else {}
    if not clients:
        raise KeysError(f"no client public keys in {folder}: every client would be refused "
                        f"(pi-a3c keys generate {root} --client NAME adds one)")
    return ServerKeys(public, secret, frozenset(clients), root, clients)


def load_client_keys(directory: str | os.PathLike, name: str = DEFAULT_CLIENTS[0]
                     ) -> ClientKeys:
    """``server.key`` of ``directory`` and the client pair ``clients/NAME.key_secret``."""
    root = Path(directory)
    server_public = _load_public(root / f"{SERVER_NAME}.key")
    pair = root / CLIENTS_DIR / f"{name}.key_secret"
    if not pair.exists():
        raise KeysError(f"no key pair for client {name!r}: {pair} is missing")
    public, secret = _load_pair(pair)
    return ClientKeys(server_public, public, secret, name, root)


# ---------------------------------------------------------------------------------------------
# Sockets
# ---------------------------------------------------------------------------------------------


def secure_server_socket(sock: zmq.Socket, keys: ServerKeys | None, domain: str) -> None:
    """Make ``sock`` (before it binds) a CURVE server checked against the ZAP ``domain``."""
    if keys is None:
        return
    sock.setsockopt(zmq.ZAP_DOMAIN, domain.encode())
    sock.setsockopt(zmq.CURVE_SERVER, 1)
    sock.setsockopt(zmq.CURVE_SECRETKEY, keys.secret)


def secure_client_socket(sock: zmq.Socket, keys: ClientKeys | None) -> None:
    """Make ``sock`` (before it connects) a CURVE client of the server named in ``keys``."""
    if keys is None:
        return
    sock.setsockopt(zmq.CURVE_SERVERKEY, keys.server_public)
    sock.setsockopt(zmq.CURVE_PUBLICKEY, keys.public)
    sock.setsockopt(zmq.CURVE_SECRETKEY, keys.secret)


class AuthWatch:
    """Watches a client socket for a refused handshake, so that a timeout can say why.

    A socket monitor costs an inproc pair; it is made only for a socket with keys."""

    _EVENTS = (zmq.EVENT_HANDSHAKE_FAILED_AUTH | zmq.EVENT_HANDSHAKE_FAILED_PROTOCOL
               | zmq.EVENT_HANDSHAKE_FAILED_NO_DETAIL)

    def __init__(self, sock: zmq.Socket) -> None:
        self._monitor = sock.get_monitor_socket(self._EVENTS)
        self.failure: str | None = None

    def check(self) -> str | None:
        """The last handshake failure seen (None when there was none)."""
        from zmq.utils.monitor import recv_monitor_message

        while self._monitor.poll(0, zmq.POLLIN):
            event = recv_monitor_message(self._monitor)
            if event["event"] == zmq.EVENT_HANDSHAKE_FAILED_AUTH:
                self.failure = ("the server refused this client's CURVE key (is its public "
                                "key in the server's clients/ folder, and does its role "
                                "allow this socket? a stats key may read stats only)")
            elif event["event"] == zmq.EVENT_HANDSHAKE_FAILED_PROTOCOL:
                self.failure = ("the CURVE handshake failed (does the server use keys, and "
                                "is server.key its public key?)")
            else:
                self.failure = "the security handshake with the server failed"
        return self.failure

    def close(self, sock: zmq.Socket | None = None) -> None:
        """Stop watching ``sock`` (the watched socket, still open), then close the monitor.

        The order matters: libzmq's I/O thread sends each event to the monitor with a
        blocking send, so a monitor closed while its socket still reports events (a client
        whose handshakes keep failing reconnects every 100 ms) blocks that I/O thread, and
        with it every socket of the context, for good."""
        if sock is not None and not sock.closed:
            self.check()  # drain, so that the stop event finds room
            try:
                sock.disable_monitor()
            except zmq.ZMQError:
                pass
        self._monitor.close(linger=0)


# ---------------------------------------------------------------------------------------------
# The ZAP handler
# ---------------------------------------------------------------------------------------------


@dataclass
class AuthCounters:
    """Handshakes of one domain, updated by the ZAP thread and read by its owner."""

    allowed_keys: int
    roles: tuple[str, ...] = (ROLE_WORKER,)
    """The key roles this domain accepts."""
    accepted: int = 0
    refused: int = 0
    refused_role: int = 0
    """Of ``refused``: known keys whose role may not use this socket."""
    refused_keys: dict[str, int] = field(default_factory=dict)
    """Refused client public keys (Z85) with their counts, the first few only."""

    def as_dict(self) -> dict[str, Any]:
        return {"mechanism": "curve", "allowed_keys": self.allowed_keys,
                "roles": list(self.roles), "accepted": self.accepted,
                "refused": self.refused, "refused_role": self.refused_role,
                "refused_keys": dict(self.refused_keys)}


class AllowList:
    """The client public keys a listening socket accepts: the ``*.key`` files of its
    ``clients/`` folder, read again when the folder changes, so that a client added with
    ``pi-a3c keys generate DIR --client NAME`` is let in, and one whose ``.key`` is deleted is
    locked out, without a restart. The check runs at each handshake (rare: once per
    connection), so a changed folder is seen at the next one; a connection already made
    stays until it is closed (CURVE checks keys at the handshake only).

    A key file that cannot be read is left out with one warning; a folder that cannot be
    listed keeps the last list read (a transient error must not lock every client out)."""

    def __init__(self, folder: Path, initial: Mapping[bytes, tuple[str, str]]) -> None:
        self.folder = folder
        self._keys: dict[bytes, tuple[str, str]] = dict(initial)
        self._seen: tuple | None = ()  # read again at the first handshake
        self._warned: set[str] = set()

    def _signature(self) -> tuple | None:
        """What changes when a key file is added, removed or rewritten (None: unlistable)."""
        try:
            return tuple(sorted((p.name, st.st_mtime_ns, st.st_size)
                                for p in self.folder.glob("*.key") for st in (p.stat(),)))
        except OSError:
            return None

    def current(self) -> dict[bytes, tuple[str, str]]:
        """Each accepted public key (Z85) -> (its name, its role)."""
        seen = self._signature()
        if seen is None or seen == self._seen:
            return self._keys
        # ``initial`` came from the same folder moments earlier; reading it again at the
        # first handshake closes the gap between that load and this list's start.
        keys: dict[bytes, tuple[str, str]] = {}
        for path in (self.folder / name for name, _, _ in seen):  # the files just listed
            try:
                keys[_load_public(path)] = (path.stem, key_role(path))
            except KeysError as exc:
                if str(path) not in self._warned:
                    self._warned.add(str(path))
                    log.warning("allow-list: %s; that key is not accepted", exc)
        if keys != self._keys:
            log.info("allow-list of %s now has %d client key(s)", self.folder, len(keys))
        self._keys, self._seen = keys, seen
        return self._keys


class ZapHandler:
    """ZeroMQ's authentication handler for one context (see the module doc).

    ``ZapHandler.for_context(ctx)`` starts it once per context; ``register(domain, keys)``
    adds a listening socket's allow-list, ``unregister(domain)`` removes it."""

    _handlers: dict[int, "ZapHandler"] = {}
    _lock = threading.Lock()

    def __init__(self, context: zmq.Context) -> None:
        self._context = context
        self._domains: dict[bytes, tuple[AllowList, AuthCounters, frozenset[str]]] = {}
        self._stop = threading.Event()
        self._bound = threading.Event()
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._serve, name="zap-handler", daemon=True)
        self._thread.start()
        if not self._bound.wait(10.0) or self._error is not None:
            raise RuntimeError(f"the ZAP handler could not start: {self._error}")

    @classmethod
    def for_context(cls, context: zmq.Context) -> "ZapHandler":
        with cls._lock:
            handler = cls._handlers.get(id(context))
            if handler is None or not handler._thread.is_alive() or handler._context.closed:
                handler = cls(context)
                cls._handlers[id(context)] = handler
            return handler

    def register(self, domain: str, keys: ServerKeys,
                 roles: frozenset[str] = WORKER_ONLY) -> AuthCounters:
        """Accept, on ``domain``, the keys of ``keys``' folder whose role is in ``roles``."""
        initial = keys.clients or {k: (k.decode(), ROLE_WORKER) for k in keys.allowed}
        allow = AllowList(keys.directory / CLIENTS_DIR, initial)
        counters = AuthCounters(allowed_keys=len(keys.allowed), roles=tuple(sorted(roles)))
        self._domains[domain.encode()] = (allow, counters, frozenset(roles))
        return counters

    def unregister(self, domain: str) -> None:
        self._domains.pop(domain.encode(), None)

    def _serve(self) -> None:
        try:
            sock = self._context.socket(zmq.REP)
            sock.setsockopt(zmq.LINGER, 0)
            sock.bind(ZAP_ENDPOINT)
        except zmq.ZMQError as exc:
            self._error = exc
            self._bound.set()
            return
        self._bound.set()
        try:
            while not self._stop.is_set():
                try:
                    if not sock.poll(200, zmq.POLLIN):
                        continue
                    request = sock.recv_multipart()
                except zmq.ContextTerminated:
                    return
                sock.send_multipart(self._answer(request))
        except zmq.ContextTerminated:
            return
        finally:
            sock.close(linger=0)

    def _answer(self, request: list[bytes]) -> list[bytes]:
        """A ZAP reply: version, request id, status code and text, user id, metadata."""
        if len(request) < 6:
            return [b"1.0", request[1] if len(request) > 1 else b"", b"500",
                    b"malformed ZAP request", b"", b""]
        version, request_id, domain, _address, _identity, mechanism = request[:6]
        credentials = request[6:]
        entry = self._domains.get(domain)
        if entry is None:
            # A socket that asked for no allow-list (no keys): nothing to check.
            ok = mechanism == b"NULL"
            return [version, request_id, b"200" if ok else b"400",
                    b"OK" if ok else b"no allow-list for this domain", b"", b""]
        allow, counters, roles = entry
        allowed = allow.current()
        counters.allowed_keys = len(allowed)
        key = credentials[0] if mechanism == b"CURVE" and credentials else None
        known = allowed.get(zmq.utils.z85.encode(key)) if key is not None else None
        if known is not None and known[1] in roles:
            counters.accepted += 1
            # User-Id: the key's name, attached by ZeroMQ to every message of this peer.
            return [version, request_id, b"200", b"OK", known[0].encode(), b""]
        counters.refused += 1
        why = b"client key not in the allow-list"
        if known is not None:
            counters.refused_role += 1
            why = f"a {known[1]} key may not use this socket".encode()
        text = zmq.utils.z85.encode(key).decode() if key is not None else mechanism.decode()
        if text in counters.refused_keys or len(counters.refused_keys) < _MAX_REFUSED_KEYS:
            counters.refused_keys[text] = counters.refused_keys.get(text, 0) + 1
        return [version, request_id, b"400", why, b"", b""]


def listen_securely(sock: zmq.Socket, keys: ServerKeys | None, domain: str,
                    roles: frozenset[str] = WORKER_ONLY) -> AuthCounters | None:
    """CURVE and the allow-list (the keys of ``roles`` only) on ``sock`` (call before it
    binds); its counters, or None without keys."""
    if keys is None:
        return None
    counters = ZapHandler.for_context(sock.context).register(domain, keys, roles)
    secure_server_socket(sock, keys, domain)
    return counters


# ---------------------------------------------------------------------------------------------
# Where a socket may listen
# ---------------------------------------------------------------------------------------------


def is_loopback(endpoint: str) -> bool:
    """Whether only this host can reach ``endpoint`` (``ipc://``, ``inproc://``, or TCP on a
    loopback address or ``localhost``); a wildcard or an interface name is not. The endpoint
    is parsed by `transport.endpoint` (a malformed one raises its ``EndpointError``)."""
    from transport.endpoint import parse_endpoint

    ep = parse_endpoint(endpoint, bind=True)
    if ep.scheme in ("ipc", "inproc"):
        return True
    host = ep.host.strip("[]")
    if host in ("localhost", "lo"):
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:  # a host name, an interface name or the * wildcard
        return False


def check_bind(endpoint: str, keys: Any, insecure: bool, what: str) -> None:
    """Refuse to listen beyond loopback without keys (``ValueError``) unless ``insecure``,
    which logs one warning line instead."""
    if keys is not None or is_loopback(endpoint):
        return
    if not insecure:
        raise ValueError(f"refusing to bind the {what} to {endpoint} without keys: other hosts "
                         f"could read the weights and push gradients. Give --keys DIR "
                         f"(pi-a3c keys generate DIR), bind to 127.0.0.1, or pass --insecure "
                         f"on a network you trust")
    log.warning("WARNING: the %s listens on %s without authentication or encryption "
                "(--insecure): anyone who reaches it can read the weights and push", what,
                endpoint)

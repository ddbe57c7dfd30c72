"""Authenticated, encrypted capture network with ZeroMQ CURVE (``vhcap keys DIR``, ``--keys DIR``).

``vhcap keys DIR --clients N`` writes::

    DIR/server/server.key          the server's public key      -> every client PC
    DIR/server/server.key_secret   the server's secret key      -> the server PC only
    DIR/clients/client_<i>.key_secret   client i's secret key   -> client PC i only
    DIR/authorized/client_<i>.key  the clients' public keys     -> the server PC (the clients it accepts)

The server accepts exactly the clients whose public keys are in ``DIR/authorized``; anyone else's connection is
refused during the CURVE handshake (and logged), before a single message of theirs is read.
"""

from __future__ import annotations

import logging
import shutil
from pathlib import Path

import zmq
import zmq.auth
from zmq.auth.thread import ThreadAuthenticator

log = logging.getLogger(__name__)


class CurveKeyError(ValueError):
    """Key files that are missing or unreadable (the text names the file)."""


def make_keys(directory: str | Path, n_clients: int = 2) -> list[Path]:
    """Create a server key pair and ``n_clients`` client key pairs under ``directory`` (see the module docstring)."""
    if not zmq.has("curve"):
        raise CurveKeyError("this pyzmq was built without CURVE support (libsodium)")
    if n_clients < 1:
        raise CurveKeyError(f"need at least one client key, asked for {n_clients}")
    root = Path(directory)
    server, clients, authorized = root / "server", root / "clients", root / "authorized"
    for d in (server, clients, authorized):
        d.mkdir(parents=True, exist_ok=True)
    if (server / "server.key_secret").exists():
        raise CurveKeyError(f"{server / 'server.key_secret'} exists: refusing to overwrite keys (delete {root} first)")
    written = [Path(p) for p in zmq.auth.create_certificates(server, "server")]
    for i in range(n_clients):
        public, secret = (Path(p) for p in zmq.auth.create_certificates(clients, f"client_{i}"))
        shutil.move(str(public), authorized / public.name)
        written += [authorized / public.name, secret]
    for secret in root.rglob("*.key_secret"):
        secret.chmod(0o600)
    return written


def _load(path: Path, *, secret: bool) -> tuple[bytes, bytes | None]:
    if not path.is_file():
        raise CurveKeyError(f"{path}: no such key file")
    try:
        public, secret_key = zmq.auth.load_certificate(path)
    except (ValueError, OSError) as exc:
        raise CurveKeyError(f"{path}: not a ZeroMQ certificate ({exc})") from None
    if secret and secret_key is None:
        raise CurveKeyError(f"{path}: holds no secret key")
    return public, secret_key


class _RefusalLog:
    """Hands pyzmq's ZAP logging to ours, turning its refusals into warnings."""

    def debug(self, message: str, *args) -> None:
        if message.startswith("ZAP reply") and args and args[0] != b"200":
            log.warning("refused a client at the CURVE handshake: %s", args[1].decode(errors="replace"))
        else:
            log.debug(message, *args)

    def __getattr__(self, name: str):
        return getattr(log, name)


def secure_server(socket: zmq.Socket, context: zmq.Context, directory: str | Path) -> ThreadAuthenticator:
    """Make ``socket`` a CURVE server accepting only ``directory``'s authorized clients (call before bind)."""
    root = Path(directory)
    public, secret = _load(root / "server" / "server.key_secret", secret=True)
    authorized = root / "authorized"
    if not authorized.is_dir() or not any(authorized.glob("*.key")):
        raise CurveKeyError(f"{authorized}: no client public keys (*.key): the server would accept no one")
    auth = ThreadAuthenticator(context, log=_RefusalLog())
    auth.start()
    auth.configure_curve(domain="*", location=str(authorized))
    socket.curve_secretkey = secret
    socket.curve_publickey = public
    socket.curve_server = True
    log.info("CURVE on: accepting the %d client keys in %s", len(list(authorized.glob("*.key"))), authorized)
    return auth


def secure_client(socket: zmq.Socket, directory: str | Path, *, name: str | None = None) -> None:
    """Make ``socket`` a CURVE client with its key ``DIR/clients/<name>.key_secret`` (call before connect).

    Without ``name``, the client's key is the only ``*.key_secret`` in ``DIR/clients`` (each client PC gets its own).
    """
    root = Path(directory)
    if name is None:
        found = sorted((root / "clients").glob("*.key_secret"))
        if len(found) != 1:
            raise CurveKeyError(f"{root / 'clients'}: found {len(found)} client secret keys; give --key-name (one of "
                            f"{', '.join(p.name.removesuffix('.key_secret') for p in found) or 'none'})")
        path = found[0]
    else:
        path = root / "clients" / f"{name}.key_secret"
    public, secret = _load(path, secret=True)
    server_public, _ = _load(root / "server" / "server.key", secret=False)
    socket.curve_secretkey = secret
    socket.curve_publickey = public
    socket.curve_serverkey = server_public

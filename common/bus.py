"""Zenoh sessions of the run: config loading, client sessions, the Python-run router, and `Bus`, a session that
closes every entity it declared.

Configs are the JSON5 files of `deploy/` (multicast scouting off, shared memory only for puts), with the
endpoint and mode overridden per process. Every process is a `client` of one router (docs/notes.md: since Zenoh
1.9 a hub does not relay between peers). Closing matters: a callback subscriber or queryable left declared hangs
interpreter exit, so declare through `Bus` and use it as a context manager.

A client of a secured router (`python -m deploy.router --users FILE [--tls DIR]`, docs/cluster.md) logs in
with its role's user and password, and trusts the cluster's CA for `tls/` endpoints, from the environment, so
that no password appears on a command line and every entry point works unchanged:

    HEXAPOD_ZENOH_USER=worker HEXAPOD_ZENOH_PASSWORD_FILE=cluster/worker.password \
    HEXAPOD_ZENOH_CA=cluster/ca.pem python -m feasibility_workers.worker --endpoint tls/10.0.0.2:7447 ...

With none of them set (loopback runs) nothing changes.
"""

from __future__ import annotations

import json
import os
import socket
import threading
from pathlib import Path
from typing import Any

import zenoh

DEPLOY = Path(__file__).resolve().parent.parent / "deploy"
CLIENT_CONFIG = DEPLOY / "zenoh_client.json5"
ROUTER_CONFIG = DEPLOY / "zenoh_router.json5"


ENV_USER, ENV_PASSWORD, ENV_PASSWORD_FILE, ENV_CA = (
    "HEXAPOD_ZENOH_USER", "HEXAPOD_ZENOH_PASSWORD", "HEXAPOD_ZENOH_PASSWORD_FILE", "HEXAPOD_ZENOH_CA")


def credentials(environ=None) -> dict[str, Any]:
    """Config overrides for a client of a secured router, from the environment (empty when none is set): the
    user/password login (`HEXAPOD_ZENOH_USER` with `HEXAPOD_ZENOH_PASSWORD` or `..._PASSWORD_FILE`) and the CA
    that `tls/` endpoints are checked against (`HEXAPOD_ZENOH_CA`)."""
    env = os.environ if environ is None else environ
    out: dict[str, Any] = {}
    user = env.get(ENV_USER, "")
    if user:
        password = env.get(ENV_PASSWORD, "")
        if not password and env.get(ENV_PASSWORD_FILE):
            try:
                with open(env[ENV_PASSWORD_FILE]) as f:
                    password = f.read().strip()
            except OSError as e:
                raise ValueError(f"{ENV_PASSWORD_FILE}: cannot read {env[ENV_PASSWORD_FILE]!r}: {e}") from None
        if not password:
            raise ValueError(f"{ENV_USER} is set ({user!r}) but neither {ENV_PASSWORD} nor {ENV_PASSWORD_FILE}")
        out["transport/auth/usrpwd"] = {"user": user, "password": password}
    ca = env.get(ENV_CA, "")
    if ca:
        if not os.path.isfile(ca):
            raise ValueError(f"{ENV_CA}: no such file {ca!r}")
        out["transport/link/tls/root_ca_certificate"] = os.path.abspath(ca)
    return out


def free_endpoint(host: str = "127.0.0.1") -> str:
    """A `tcp/<host>:<port>` endpoint on a currently free port (for tests and benches)."""
    with socket.socket() as s:
        s.bind((host, 0))
        return f"tcp/{host}:{s.getsockname()[1]}"


def load_config(
    endpoint: str | None = None,
    mode: str = "client",
    path: str | Path | None = None,
    listen: bool | None = None,
    overrides: dict[str, Any] | None = None,
) -> zenoh.Config:
    """Zenoh config from a deploy/ JSON5 file with overrides.

    endpoint: replaces "connect/endpoints" (or "listen/endpoints" when listening). mode: "client", "peer" or
    "router". path: the JSON5 file (default: zenoh_router.json5 for a router, zenoh_client.json5 otherwise).
    listen: whether `endpoint` is listened on (default: only for a router). overrides: config key → JSON value.
    A client or peer also takes its login and CA from the environment (`credentials`); a router is configured
    by deploy.router.
    """
    if mode not in ("client", "peer", "router"):
        raise ValueError(f"mode must be client, peer or router, not {mode!r}")
    path = Path(path) if path is not None else (ROUTER_CONFIG if mode == "router" else CLIENT_CONFIG)
    cfg = zenoh.Config.from_file(str(path))
    cfg.insert_json5("mode", json.dumps(mode))
    cfg.insert_json5("scouting/multicast/enabled", "false")
    if endpoint is not None:
        listen = (mode == "router") if listen is None else listen
        cfg.insert_json5("listen/endpoints" if listen else "connect/endpoints", json.dumps([endpoint]))
        if listen:
            cfg.insert_json5("connect/endpoints", "[]")
    if mode != "router":
        overrides = {**credentials(), **(overrides or {})}
    for key, value in (overrides or {}).items():
        cfg.insert_json5(key, json.dumps(value))
    return cfg


class Bus:
    """A Zenoh session plus every entity declared through it; `close()` (or leaving `with`) undeclares them in
    reverse order, then closes the session. Thread-safe declare/close."""

    def __init__(self, session: zenoh.Session):
        self.session = session
        self._entities: list = []
        self._lock = threading.Lock()
        self._closed = False

    def _keep(self, entity):
        with self._lock:
            if self._closed:
                entity.undeclare()
                raise RuntimeError("bus is closed")
            self._entities.append(entity)
        return entity

    # ----- declarations (all closed by close()) ----------------------------------------------------------------
    def queryable(self, key: str, handler, complete: bool | None = None) -> zenoh.Queryable:
        return self._keep(self.session.declare_queryable(key, handler, complete=complete))

    def subscriber(self, key: str, handler) -> zenoh.Subscriber:
        """Subscribe; for weights pass `zenoh.handlers.RingChannel(1)` so only the newest is kept."""
        return self._keep(self.session.declare_subscriber(key, handler))

    def subscribe_latest(self, key: str) -> zenoh.Subscriber:
        """A subscriber keeping only the newest sample (RingChannel(1)): `sub.try_recv()` gives it or None.
        For weights: a slow actor skips versions instead of pushing back on the learner."""
        return self.subscriber(key, zenoh.handlers.RingChannel(1))

    def publisher(self, key: str, block: bool = True, express: bool | None = None) -> zenoh.Publisher:
        """A publisher with congestion control BLOCK (experience must not be dropped) unless block=False."""
        cc = zenoh.CongestionControl.BLOCK if block else zenoh.CongestionControl.DROP
        return self._keep(self.session.declare_publisher(key, congestion_control=cc, express=express))

    def token(self, key: str) -> zenoh.LivelinessToken:
        return self._keep(self.session.liveliness().declare_token(key))

    def liveliness_subscriber(self, key: str, handler, history: bool = True) -> zenoh.Subscriber:
        """Liveliness changes on `key`; with history=True the tokens already alive are reported first."""
        return self._keep(self.session.liveliness().declare_subscriber(key, handler, history=history))

    # ----- one-shot operations ---------------------------------------------------------------------------------
    def put(self, key: str, payload: bytes, block: bool = True) -> None:
        """Put with congestion control BLOCK (default) or DROP."""
        cc = zenoh.CongestionControl.BLOCK if block else zenoh.CongestionControl.DROP
        self.session.put(key, payload, congestion_control=cc)

    def get(self, key: str, handler=None, **kw):
        """`Session.get` passthrough (see zenoh docs for keyword arguments)."""
        return self.session.get(key, handler, **kw)

    def alive(self, key: str, timeout: float = 2.0) -> list[str]:
        """Key expressions of the liveliness tokens currently matching `key`."""
        return [str(r.ok.key_expr) for r in self.session.liveliness().get(key, timeout=timeout) if r.ok is not None]

    # ----- lifetime ----------------------------------------------------------------------------------------------
    @property
    def closed(self) -> bool:
        return self._closed

    def close(self) -> None:
        with self._lock:
            if self._closed:
                return
            self._closed = True
            entities, self._entities = self._entities[::-1], []
        for e in entities:
            try:
                e.undeclare()
            except Exception:  # already undeclared, or the session is gone: nothing left to release
                pass
        self.session.close()

    def __enter__(self) -> "Bus":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def open_session(endpoint: str | None = None, mode: str = "client", **kw) -> Bus:
    """Open a session (client of the router at `endpoint` by default). Keyword arguments go to `load_config`."""
    cfg = load_config(endpoint, mode, **kw)
    try:
        return Bus(zenoh.open(cfg))
    except zenoh.ZError as e:
        if mode == "router":
            raise ConnectionError(f"cannot start a Zenoh router listening on {endpoint}: {e}") from None
        login = os.environ.get(ENV_USER)
        hint = (f"logged in as {login!r}: check its password and the router's users file" if login else
                f"no login: a secured router needs {ENV_USER} and {ENV_PASSWORD_FILE} (docs/cluster.md)")
        raise ConnectionError(f"cannot open a Zenoh {mode} session to {endpoint or 'the configured endpoint'} "
                              f"({hint}; for tls/ endpoints also {ENV_CA}): {e}") from None


def router(endpoint: str, **kw) -> Bus:
    """Run a Zenoh router in this process, listening on `endpoint` (e.g. tcp/127.0.0.1:7447). Close it last."""
    return open_session(endpoint, mode="router", **kw)

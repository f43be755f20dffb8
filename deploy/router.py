"""A Zenoh router of a run, for runs that span hosts (docs/cluster.md). No zenohd is needed: Python runs it.

    python -m deploy.router --listen tcp/127.0.0.1:7447                       # loopback, zero-config
    python -m deploy.router --listen tls/10.0.0.2:7447 --connect tls/10.0.0.1:7447 \\
        --users cluster/users.txt --tls cluster                              # one router of a secured mesh

Every process of a host is a client of its host's router; routers connect to each other (`--connect`, a router
keeps retrying) and route between their clients. With `--users`, every session must log in with a user of that
file (`user:password` per line, made by `python -m deploy.certs`), the access-control rules of
`deploy/zenoh_router_secure.json5` decide what each role may put or serve, and this router logs in to its peers
as the file's "router" user. With `--tls DIR`, `tls/` endpoints use DIR/router.pem and DIR/router.key and trust
DIR/ca.pem; with `--users`, peers are connected over tls/. SIGINT/SIGTERM stop it.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from common.bus import DEPLOY, ROUTER_CONFIG, open_session
from common.lifecycle import stop_requested
from common.cli import parser

SECURE_CONFIG = DEPLOY / "zenoh_router_secure.json5"
ROUTER_USER = "router"


@dataclass
class RouterConfig:
    """One router of a run."""

    listen: list[str] = field(default_factory=lambda: ["tcp/127.0.0.1:7447"])
    """Endpoints it listens on (clients and peer routers connect there), e.g. tls/10.0.0.2:7447."""
    connect: list[str] = field(default_factory=list)
    """Peer routers it connects to (retried until they answer)."""
    users: str = ""
    """users file (user:password per line): require logins and apply the access-control rules. Empty:
    anyone who reaches the router may say anything (loopback runs)."""
    tls: str = ""
    """Directory with ca.pem, router.pem and router.key for tls/ endpoints (python -m deploy.certs)."""


def read_users(path: str | Path) -> dict[str, str]:
    """user → password of a users file; a clear error for a malformed one."""
    out: dict[str, str] = {}
    for n, line in enumerate(Path(path).read_text().splitlines(), 1):
        if not line.strip() or line.startswith("#"):
            continue
        user, sep, password = line.partition(":")
        if not sep or not user or not password:
            raise ValueError(f"{path}:{n}: expected user:password")
        out[user] = password
    return out


def overrides(cfg: RouterConfig) -> tuple[Path, dict[str, Any]]:
    """(JSON5 file, config overrides) of a router with these settings."""
    over: dict[str, Any] = {"listen/endpoints": list(cfg.listen), "connect/endpoints": list(cfg.connect)}
    path = ROUTER_CONFIG
    if cfg.users:
        users = read_users(cfg.users)
        if ROUTER_USER not in users:
            raise ValueError(f"{cfg.users}: no {ROUTER_USER!r} user (a router logs in to its peers with it)")
        path = SECURE_CONFIG
        over["transport/auth/usrpwd"] = {"user": ROUTER_USER, "password": users[ROUTER_USER],
                                         "dictionary_file": os.path.abspath(cfg.users)}
    if cfg.tls:
        files = {name: os.path.abspath(os.path.join(cfg.tls, name)) for name in ("ca.pem", "router.pem", "router.key")}
        missing = [f for f in files.values() if not os.path.isfile(f)]
        if missing:
            raise ValueError(f"--tls {cfg.tls}: missing {', '.join(missing)} (python -m deploy.certs makes them)")
        over["transport/link/tls/root_ca_certificate"] = files["ca.pem"]
        over["transport/link/tls/listen_certificate"] = files["router.pem"]
        over["transport/link/tls/listen_private_key"] = files["router.key"]
    elif any(e.startswith("tls/") for e in cfg.listen + cfg.connect):
        raise ValueError("tls/ endpoints need --tls DIR")
    if cfg.users and any(not e.startswith("tls/") for e in cfg.connect):
        raise ValueError("with --users, peer routers are reached over tls/ (a router knows a peer it connected "
                         "to only by the peer's certificate)")
    return path, over


def start(cfg: RouterConfig):
    """The running router (a `common.bus.Bus`; close it to stop)."""
    path, over = overrides(cfg)
    return open_session(None, mode="router", path=path, overrides=over)


def main(argv: list[str] | None = None) -> int:
    d = RouterConfig()
    ap = parser("python -m deploy.router", __doc__)
    ap.add_argument("--listen", action="append", default=None, metavar="ENDPOINT",
                    help=f"endpoint to listen on, repeatable (default {d.listen[0]})")
    ap.add_argument("--connect", action="append", default=[], metavar="ENDPOINT", help="peer router, repeatable")
    ap.add_argument("--users", default="", metavar="FILE", help="require logins from this users file, apply the ACL")
    ap.add_argument("--tls", default="", metavar="DIR", help="certificates for tls/ endpoints (ca.pem, router.pem/.key)")
    a = ap.parse_args(argv)
    cfg = RouterConfig(listen=a.listen or d.listen, connect=a.connect, users=a.users, tls=a.tls)
    try:
        hub = start(cfg)
    except (ValueError, OSError, ConnectionError) as e:
        ap.error(str(e))
    stop = stop_requested()
    with hub:
        print(f"router listening on {', '.join(cfg.listen)}" + (f", peers {', '.join(cfg.connect)}" if cfg.connect else "")
              + (" (logins and ACL on)" if cfg.users else ""), flush=True)
        while not stop.wait(0.5):
            pass
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

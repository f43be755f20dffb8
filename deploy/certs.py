"""Secrets of a test cluster: a self-signed CA, one router certificate, and a login per role.

    python -m deploy.certs --out cluster --hosts 10.0.0.1,10.0.0.2,router1.lab

writes into `cluster/` (mode 0700):
    ca.pem, ca.key            the cluster's CA (keep ca.key off the hosts; only ca.pem is copied around)
    router.pem, router.key    the routers' certificate, valid for every name/address in --hosts
    users.txt                 user:password per role, for `python -m deploy.router --users`
    <role>.password           each role's password alone (HEXAPOD_ZENOH_PASSWORD_FILE)

Roles: learner, actor, worker, planner (deploy.planner), user (who asks the planners for plans), monitor
(deploy.status, deploy.scale) and router. Passwords are random (32 hex digits). This is for test clusters: for
a production cluster use your CA and a secret store; the files here are what `deploy.router` and the clients
read either way. Needs the `openssl` command.
"""

from __future__ import annotations

import ipaddress
import os
import secrets
import shutil
import subprocess
import tempfile
from pathlib import Path
from common.cli import parser

ROLES = ("learner", "actor", "worker", "planner", "user", "monitor", "router")
"""The logins of a cluster: one per subject of deploy/zenoh_router_secure.json5 that logs in with a password."""
ROUTER_CN = "hexapod router"
"""Common name of the routers' certificate: deploy/zenoh_router_secure.json5 lets a peer with it route."""


def _openssl(*args: str) -> None:
    r = subprocess.run(["openssl", *args], capture_output=True, text=True)
    if r.returncode != 0:
        raise RuntimeError(f"openssl {' '.join(args[:2])} failed: {r.stderr.strip()[-500:]}")


def san(hosts: list[str]) -> str:
    """subjectAltName for these host names and addresses."""
    out = []
    for h in hosts:
        try:
            ipaddress.ip_address(h)
            out.append(f"IP:{h}")
        except ValueError:
            out.append(f"DNS:{h}")
    return ",".join(out)


def make(out: str | Path, hosts: list[str], days: int = 365) -> dict[str, Path]:
    """Write the files described above into `out` (created; existing files are replaced); their paths."""
    if shutil.which("openssl") is None:
        raise RuntimeError("the openssl command is needed (apt install openssl)")
    if not hosts:
        raise ValueError("give at least one router host name or address")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    os.chmod(out, 0o700)
    p = {n: out / n for n in ("ca.pem", "ca.key", "router.pem", "router.key", "users.txt")}
    _openssl("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", str(p["ca.key"]), "-out", str(p["ca.pem"]),
             "-days", str(days), "-subj", "/CN=hexapod test cluster CA")
    with tempfile.TemporaryDirectory() as tmp:
        csr, ext = os.path.join(tmp, "router.csr"), os.path.join(tmp, "ext.cnf")
        Path(ext).write_text(f"subjectAltName={san(hosts)}\nbasicConstraints=CA:FALSE\n"
                             "keyUsage=digitalSignature,keyEncipherment\nextendedKeyUsage=serverAuth,clientAuth\n")
        _openssl("req", "-newkey", "rsa:2048", "-nodes", "-keyout", str(p["router.key"]), "-out", csr,
                 "-subj", f"/CN={ROUTER_CN}")
        _openssl("x509", "-req", "-in", csr, "-CA", str(p["ca.pem"]), "-CAkey", str(p["ca.key"]),
                 "-CAcreateserial", "-out", str(p["router.pem"]), "-days", str(days), "-extfile", ext)
    passwords = {role: secrets.token_hex(16) for role in ROLES}
    p["users.txt"].write_text("".join(f"{r}:{pw}\n" for r, pw in passwords.items()))
    for role, pw in passwords.items():
        p[f"{role}.password"] = out / f"{role}.password"
        p[f"{role}.password"].write_text(pw + "\n")
    for f in p.values():
        os.chmod(f, 0o644 if f.suffix == ".pem" else 0o600)
    (out / "ca.srl").unlink(missing_ok=True)
    return p


def main(argv: list[str] | None = None) -> int:
    ap = parser("python -m deploy.certs", __doc__)
    ap.add_argument("--out", required=True, help="directory to write (created)")
    ap.add_argument("--hosts", required=True, help="comma-separated names/addresses the routers are reached at")
    ap.add_argument("--days", type=int, default=365, help="validity of the certificates (default %(default)s)")
    a = ap.parse_args(argv)
    try:
        files = make(a.out, [h.strip() for h in a.hosts.split(",") if h.strip()], a.days)
    except (RuntimeError, ValueError, OSError) as e:
        ap.error(str(e))
    print(f"wrote {', '.join(sorted(f.name for f in files.values()))} to {a.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

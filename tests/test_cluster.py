"""Multi-host configuration without a network: router settings, client logins from the environment, the
secrets of a test cluster, and the status view's handling of what the bus says (see also test_multihost)."""

from __future__ import annotations

import shutil
import subprocess

import pytest

from common import protocol as P
from common.bus import credentials, free_endpoint, open_session
from deploy import certs, router
from deploy.status import StatusView, render


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    if shutil.which("openssl") is None:
        pytest.skip("the openssl command is not installed")
    out = tmp_path_factory.mktemp("cluster")
    certs.make(out, ["127.0.0.1", "localhost"])
    return out


def test_test_cluster_secrets_are_a_ca_a_router_certificate_and_a_login_per_role(cluster):
    users = router.read_users(cluster / "users.txt")
    assert set(users) == set(certs.ROLES) and len(set(users.values())) == len(users)
    for role, pw in users.items():
        assert (cluster / f"{role}.password").read_text().strip() == pw
    assert (cluster / "ca.key").stat().st_mode & 0o077 == 0 and (cluster / "router.key").stat().st_mode & 0o077 == 0
    text = subprocess.run(["openssl", "x509", "-in", str(cluster / "router.pem"), "-noout", "-text"],
                          capture_output=True, text=True, check=True).stdout
    assert "IP Address:127.0.0.1" in text and "DNS:localhost" in text and f"CN = {certs.ROUTER_CN}" in text
    verify = subprocess.run(["openssl", "verify", "-CAfile", str(cluster / "ca.pem"), str(cluster / "router.pem")],
                            capture_output=True, text=True)
    assert verify.returncode == 0, verify.stderr


def test_router_settings_are_refused_with_the_reason(cluster, tmp_path):
    bad = tmp_path / "users.txt"
    bad.write_text("learner:x\n")
    with pytest.raises(ValueError, match="no 'router' user"):
        router.overrides(router.RouterConfig(users=str(bad)))
    bad.write_text("learner\n")
    with pytest.raises(ValueError, match="expected user:password"):
        router.overrides(router.RouterConfig(users=str(bad)))
    with pytest.raises(ValueError, match="tls/ endpoints need --tls"):
        router.overrides(router.RouterConfig(listen=["tls/127.0.0.1:7447"]))
    with pytest.raises(ValueError, match="reached over tls/"):
        router.overrides(router.RouterConfig(connect=["tcp/10.0.0.1:7447"], users=str(cluster / "users.txt")))
    with pytest.raises(ValueError, match="missing"):
        router.overrides(router.RouterConfig(tls=str(tmp_path)))
    path, over = router.overrides(router.RouterConfig(users=str(cluster / "users.txt"), tls=str(cluster)))
    assert path == router.SECURE_CONFIG and over["transport/auth/usrpwd"]["user"] == "router"


def test_client_login_comes_from_the_environment(cluster):
    assert credentials({}) == {}
    env = {"HEXAPOD_ZENOH_USER": "actor", "HEXAPOD_ZENOH_PASSWORD_FILE": str(cluster / "actor.password"),
           "HEXAPOD_ZENOH_CA": str(cluster / "ca.pem")}
    got = credentials(env)
    assert got["transport/auth/usrpwd"] == {"user": "actor", "password": (cluster / "actor.password").read_text().strip()}
    assert got["transport/link/tls/root_ca_certificate"] == str(cluster / "ca.pem")
    with pytest.raises(ValueError, match="neither"):
        credentials({"HEXAPOD_ZENOH_USER": "actor"})
    with pytest.raises(ValueError, match="no such file"):
        credentials({"HEXAPOD_ZENOH_CA": str(cluster / "nope.pem")})


def test_a_secured_loopback_router_takes_logins_and_refuses_the_rest(cluster, monkeypatch):
    port = free_endpoint().rsplit(":", 1)[1]
    with router.start(router.RouterConfig(listen=[f"tls/127.0.0.1:{port}"], users=str(cluster / "users.txt"),
                                          tls=str(cluster))):
        monkeypatch.setenv("HEXAPOD_ZENOH_CA", str(cluster / "ca.pem"))
        monkeypatch.setenv("HEXAPOD_ZENOH_USER", "worker")
        monkeypatch.setenv("HEXAPOD_ZENOH_PASSWORD_FILE", str(cluster / "worker.password"))
        with open_session(f"tls/127.0.0.1:{port}"):
            pass
        monkeypatch.setenv("HEXAPOD_ZENOH_PASSWORD", "wrong")
        monkeypatch.delenv("HEXAPOD_ZENOH_PASSWORD_FILE")
        with pytest.raises(ConnectionError, match="logged in as 'worker'"):
            open_session(f"tls/127.0.0.1:{port}")


def test_status_view_reads_metrics_and_drops_garbage():
    t = [100.0]
    view = StatusView("r", stale_s=5.0, clock=lambda: t[0])
    m = lambda role, i, **v: P.encode(P.Metrics(role, i, 0.0, v))  # noqa: E731
    view.feed(m("learner", "learner", version=7, env_steps=1000, total_steps=3000, env_steps_s=100.0, updates=3))
    view.feed(m("actor", "a0", version=6, env_steps_s=50.0, pool_pending=3))
    view.feed(m("worker", "w0", busy_fraction=0.5, queue=1, served=10, solve_p50=0.02))
    view.token("w0", True)
    view.token("w1", True)
    for junk in (b"", b"\x00" * 10, P.encode(P.Status("learner", "learner", 0.0, "ready", {}))[:-3]):
        view.feed(junk)
    view.feed(m("learner", "learner", version="seven", env_steps=float("nan")))  # wrong kinds read as unknown
    t[0] += 1.0
    s = view.snapshot()
    assert s["learner"]["version"] is None and s["learner"]["env_steps"] is None
    view.feed(m("learner", "learner", version=7, env_steps=1000, total_steps=3000, env_steps_s=100.0, updates=3))
    s = view.snapshot()
    assert s["learner"]["eta_s"] == pytest.approx(20.0) and s["actors"]["a0"]["lag"] == 1
    assert s["totals"] == {"actors_alive": 1, "workers_alive": 2, "requests_in_flight": 3.0, "actor_env_steps_s": 50.0}
    assert s["workers"]["w1"]["served"] is None and s["refused"]["metrics"] == 3
    t[0] += 10.0
    s = view.snapshot()
    assert not s["actors"]["a0"]["alive"] and not s["learner"]["alive"]
    assert "a0" in render(s) and "w1" in render(s)

"""Multi-host configuration without a network: router settings, client logins from the environment, the
secrets of a test cluster, what a secured router lets planners and users say, and the status view's handling of
what the bus says (see also test_multihost)."""

from __future__ import annotations

import json
import shutil
import subprocess
import threading
import time

import pytest
import zenoh
from zenoh.handlers import Callback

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


def test_every_login_of_the_secured_config_is_a_role_of_the_cluster_secrets():
    """deploy.certs makes a password for exactly the users the access-control subjects name."""
    cfg = zenoh.Config.from_file(str(router.SECURE_CONFIG))
    subjects = json.loads(cfg.get_json("access_control/subjects"))
    names = {u for subject in subjects for u in subject["usernames"] or ()}
    assert names == set(certs.ROLES), names


def _login(endpoint: str, cluster, role: str):
    password = (cluster / f"{role}.password").read_text().strip()
    return open_session(endpoint, overrides={"transport/auth/usrpwd": {"user": role, "password": password}})


def _answers(bus, key: str, timeout: float = 2.0) -> list[bytes]:
    return [r.ok.payload.to_bytes() for r in bus.get(key, payload=b"plan me", timeout=timeout) if r.ok is not None]


def test_on_a_secured_router_only_planners_answer_plan_queries(cluster, monkeypatch):
    """A "planner" login serves the planner key and a "user" login's get reaches it; a queryable a user or an
    actor declares there is dropped at the router (another session's get finds no answer), as are their planner
    tokens and planner metrics (watched from a fourth session: a session sees its own at home). Fake
    queryables: the ACL, not the planner, is under test."""
    run = "acl"
    port = free_endpoint().rsplit(":", 1)[1]
    endpoint = f"tls/127.0.0.1:{port}"
    monkeypatch.setenv("HEXAPOD_ZENOH_CA", str(cluster / "ca.pem"))

    def serve(bus, pid: str) -> None:
        def on_query(query):
            with query:
                query.reply(P.keys.planner(run, pid), f"plan from {pid}".encode())

        bus.queryable(P.keys.planner(run, pid), Callback(on_query))
        bus.token(P.keys.planner_liveliness(run, pid))
        bus.put(P.keys.metrics(run, "planner", pid), P.encode(P.Metrics.of("planner", pid, {"served": 1})))

    with router.start(router.RouterConfig(listen=[endpoint], users=str(cluster / "users.txt"), tls=str(cluster))), \
            _login(endpoint, cluster, "planner") as planner, _login(endpoint, cluster, "user") as user, \
            _login(endpoint, cluster, "actor") as actor, _login(endpoint, cluster, "monitor") as monitor:
        seen = []
        monitor.subscriber(P.keys.metrics(run, "planner"), Callback(lambda s: seen.append(str(s.key_expr))))
        time.sleep(0.5)  # the subscription reaches the router before the puts
        serve(planner, "p0")
        serve(user, "u0")
        serve(actor, "a0")
        deadline = time.monotonic() + 10
        while not _answers(user, P.keys.planner(run, "p0")) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert _answers(user, P.keys.planner(run, "p0")) == [b"plan from p0"]
        time.sleep(0.5)  # the other declarations had as long to arrive
        assert _answers(actor, P.keys.planner(run, "u0")) == [] and _answers(planner, P.keys.planner(run, "u0")) == []
        assert _answers(user, P.keys.planner(run, "a0")) == []
        assert [P.keys.worker_id(k) for k in monitor.alive(P.keys.planner_liveliness(run))] == ["p0"]
        assert seen == [P.keys.metrics(run, "planner", "p0")], seen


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
    assert s["totals"] == {"actors_alive": 1, "workers_alive": 2, "planners_alive": 0, "requests_in_flight": 3.0,
                           "actor_env_steps_s": 50.0}
    assert s["planners"] == {} and "planner" not in render(s)
    assert s["workers"]["w1"]["served"] is None and s["refused"]["metrics"] == 3
    t[0] += 10.0
    s = view.snapshot()
    assert not s["actors"]["a0"]["alive"] and not s["learner"]["alive"]
    assert "a0" in render(s) and "w1" in render(s)


def test_status_view_lists_planners_beside_the_workers():
    """Planners (deploy.planner) show requests served, median request latency (of the latest window that served
    any: an idle window has no latency) and busy share from their Metrics; alive is their token's; a worker and
    a planner of the same id are two rows."""
    view = StatusView("r", stale_s=5.0, clock=lambda: 100.0)
    values = {"served": 11, "errors": 1, "rejected_busy": 3, "window_served": 2, "busy_fraction": 0.5,
              "solve_p50": 1.5, "solve_p95": 4.0, "queue": 0, "status_ok": 9}
    view.feed(P.encode(P.Metrics.of("planner", "p0", values)))
    idle = {**values, "served": 12, "window_served": 0, "busy_fraction": 0.25, "solve_p50": 0.0, "queue": 1}
    view.feed(P.encode(P.Metrics.of("planner", "p0", idle)))
    view.feed(P.encode(P.Status("planner", "p0", 0.0, "ready", {"served": 0})))
    view.token("p0", True, "planner")
    view.token("p1", True, "planner")
    view.token("p0", True)  # a worker p0
    view.feed(P.encode(P.Metrics("planner", "p2", 0.0, {"served": "lots", "solve_p50": float("nan")})))
    s = view.snapshot()
    assert s["planners"]["p0"] == {"alive": True, "age_s": 0.0, "served": 12.0, "latency_p50_s": 1.5, "busy": 0.25,
                                   "queue": 1.0, "errors": 1.0, "state": "ready"}
    assert s["planners"]["p1"]["alive"] and s["planners"]["p1"]["served"] is None
    assert not s["planners"]["p2"]["alive"] and s["planners"]["p2"]["served"] is None  # wrong kinds read as unknown
    assert set(s["workers"]) == {"p0"} and s["totals"]["planners_alive"] == 2 and s["totals"]["workers_alive"] == 1
    table = render(s)
    assert "planners 2 alive" in table
    row = next(line for line in table.splitlines() if line.startswith("p0") and "ready" in line and "1.50" in line)
    assert row.split()[:7] == ["p0", "yes", "12", "1.50", "0.25", "1", "1"], row


def test_status_watch_sees_planner_tokens_and_metrics(zenoh_hub, run_name):
    """deploy.status on a live bus: a planner's liveliness token and its Metrics make its row."""
    from deploy.status import watch

    with open_session(zenoh_hub) as bus:
        bus.token(P.keys.planner_liveliness(run_name, "p0"))
        stop = time.monotonic() + 1.5

        def metrics():
            while time.monotonic() < stop:
                bus.put(P.keys.metrics(run_name, "planner", "p0"),
                        P.encode(P.Metrics.of("planner", "p0", {"served": 3, "window_served": 1, "solve_p50": 0.4})))
                time.sleep(0.1)

        t = threading.Thread(target=metrics)
        t.start()
        try:
            s = watch(zenoh_hub, run_name, gather_s=1.0, period_s=1.0, once=True, stale_s=5.0, out=None)
        finally:
            t.join()
    assert s["planners"]["p0"]["alive"] and s["planners"]["p0"]["served"] == 3, s["planners"]
    assert s["planners"]["p0"]["latency_p50_s"] == 0.4 and s["workers"] == {}

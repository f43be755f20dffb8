"""The planner service over real Zenoh (deploy.planner, deploy.planner_client): planner processes on a loopback
router answer plan requests, share a burst, refuse bad requests and keep serving, and a planner killed under
load leaves no client hanging."""

import json
import os
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from common import protocol as P
from common.bus import free_endpoint, open_session, router
from common.plan import check_plan, load_plan
from deploy.planner_client import PlannerClient, PlannerError
from tests.test_planning import hex_course

RUN = "plantest"


def start_planner(endpoint: str, pid: str) -> subprocess.Popen:
    proc = subprocess.Popen([sys.executable, "-m", "deploy.planner", "--endpoint", endpoint, "--run", RUN, "--id", pid,
                             "--metrics-period", "0.5"], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    first = proc.stdout.readline().split()
    assert first[:1] == ["ready"] and first[-1] == P.keys.planner(RUN, pid), first
    return proc


@pytest.fixture(scope="module")
def service():
    endpoint = free_endpoint()
    with router(endpoint):
        procs = [start_planner(endpoint, f"p{i}") for i in range(2)]
        try:
            with open_session(endpoint) as bus, PlannerClient(bus, RUN) as client:
                assert client.wait_for_planners(2, timeout=20)
                yield endpoint, bus, client
        finally:
            for p in procs:
                p.terminate()
            for p in procs:
                p.wait(timeout=30)


def request(rid, start=(0.25, 0.3), target=(0.65, 0.3), budget=20.0, rows=None):
    piles = np.asarray(rows if rows is not None else hex_course(), dtype=float)
    return P.PlanRequest(rid, piles, None, list(start), list(target), budget)


def test_a_plan_comes_back_ok_and_checked(service):
    _, _, client = service
    req = request("ok-1")
    reply = client.plan(req)
    assert reply.request_id == "ok-1" and reply.status == "ok", reply.reason
    plan = json.loads(reply.plan)
    assert check_plan(load_plan(plan))["ok"]
    for step in plan["steps"]:  # every foothold is one of the request's piles
        feet = np.asarray(step["feet"])
        assert np.min(np.linalg.norm(feet[:, None] - req.piles[None], axis=2), axis=1).max() < 1e-9
    assert reply.summary["steps"] == len(plan["steps"]) and reply.summary["final_dist_mm"] <= 100


def test_invalid_field_is_a_status_not_an_error(service):
    _, _, client = service
    rows = hex_course()
    reply = client.plan(request("dup", rows=rows + [rows[0]]))
    assert reply.status == "invalid_field" and "duplicate" in reply.reason and reply.plan is None


def test_two_planners_share_a_burst(service):
    _, _, client = service
    replies, threads = [], []
    for i in range(6):
        t = threading.Thread(target=lambda i=i: replies.append(client.plan(request(f"burst-{i}", target=(0.6, 0.2 + 0.03 * i)))))
        t.start()
        threads.append(t)
    for t in threads:
        t.join(timeout=120)
    assert len(replies) == 6 and all(r.status == "ok" for r in replies), [r.reason for r in replies]
    assert {r.planner_id for r in replies} == {"p0", "p1"}


@pytest.mark.parametrize("payload, words", [
    (b"\x00garbage", "malformed"),
    (b"\xc1" * (300 * 1024), "cap"),
    (P.encode(P.Status("user", "x", 0.0, "hello")), "expected plan_req"),
])
def test_bad_requests_get_error_replies_and_the_planner_keeps_serving(service, payload, words):
    _, bus, client = service
    replies = list(bus.get(P.keys.planner(RUN, "p0"), payload=payload, timeout=10))
    assert len(replies) == 1 and replies[0].err is not None
    err = P.decode(replies[0].err.payload.to_bytes(), expect=P.ErrorReply)
    assert err.code == "malformed" and (words in err.message or words == "malformed")
    assert client.plan(request("after-bad", budget=20)).status == "ok"


def test_wrong_schema_version_is_refused(service):
    from common.codec import packb

    _, bus, _ = service
    body = {"type": "plan_req", "v": P.SCHEMA_VERSION + 1, "request_id": 1}
    replies = list(bus.get(P.keys.planner(RUN, "p1"), payload=packb(body), timeout=10))
    err = P.decode(replies[0].err.payload.to_bytes(), expect=P.ErrorReply)
    assert err.code == "malformed" and "schema version" in err.message


def test_cli_as_a_client_of_the_service(service, tmp_path):
    endpoint, _, _ = service
    field = tmp_path / "f.csv"
    field.write_text("".join(f"{x},{y},{z}\n" for x, y, z in hex_course()))
    out = tmp_path / "plan.json"
    p = subprocess.run([sys.executable, "-m", "deploy.plan", "--field", str(field), "--start", "0.25,0.3",
                        "--target", "0.6,0.35", "--endpoint", endpoint, "--run", RUN, "--out", str(out)],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    summary = json.loads(p.stdout.strip().splitlines()[-1])
    assert summary["status"] == "ok" and summary["planner"] in ("p0", "p1")
    assert check_plan(load_plan(json.loads(out.read_text())))["ok"]


def test_kill_9_under_load_leaves_no_client_hanging(service):
    endpoint, bus, _ = service
    victim = start_planner(endpoint, "p9")
    gap = hex_course(x_max=1.3, gap=(0.45, 0.95))  # unreachable target: every planner searches its whole budget
    outcomes = []
    with PlannerClient(bus, RUN) as client:
        assert client.wait_for_planners(3, timeout=20)

        def ask(i):
            try:
                outcomes.append(client.plan(request(f"kill-{i}", (0.2, 0.3), (1.15, 0.3), budget=4.0, rows=gap)).status)
            except PlannerError as e:
                outcomes.append(e.code)

        threads = [threading.Thread(target=ask, args=(i,), daemon=True) for i in range(4)]
        for t in threads:
            t.start()
        time.sleep(1.5)  # p9 holds one of them by now
        os.kill(victim.pid, signal.SIGKILL)
        victim.wait(timeout=10)
        deadline = time.monotonic() + 4.0 + client.grace_s + 30
        for t in threads:
            t.join(timeout=max(0.0, deadline - time.monotonic()))
        assert not any(t.is_alive() for t in threads), "a client hangs"
    assert len(outcomes) == 4
    assert all(o in ("partial", "no_solution", "timeout", "unavailable") for o in outcomes), outcomes

"""A run across hosts, the hosts being three network namespaces joined by veth pairs (host A — host B — host C),
one secured router per host (logins, access control, TLS), processes started by hand as docs/cluster.md says:

    A: router, learner, actor          B: router (→ A), worker w0          C: router (→ B), worker w1 (mid-run)

Only the namespaces' own addresses are used. Needs root and `ip netns` (CI runs as root); otherwise skipped with
the reason.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import textwrap
import time

import pytest

from deploy import certs

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PORT = 7447
TAG = f"hx{os.getpid() % 10000}"
NET = 10 + os.getpid() % 200  # 10.NET.1.0/24 joins A and B, 10.NET.2.0/24 joins B and C
ADDR = {"A": f"10.{NET}.1.1", "B1": f"10.{NET}.1.2", "B2": f"10.{NET}.2.2", "C": f"10.{NET}.2.3"}
RUN = "multihost"
SMALL_POLICY = ["--set", "policy.init_selector_loc=-1.2", "policy.init_log_std=-1.6"]
"""As in test_local: a policy stepping onto the nearest piles, so that many proposals reach the workers."""


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], capture_output=True, text=True, check=check)


def _why_not() -> str | None:
    if shutil.which("ip") is None:
        return "the ip command (iproute2) is not installed"
    if os.geteuid() != 0:
        return "network namespaces need root"
    if shutil.which("openssl") is None:
        return "the openssl command is not installed"
    r = _ip("netns", "add", f"{TAG}probe", check=False)
    if r.returncode != 0:
        return f"ip netns add failed: {r.stderr.strip()}"
    _ip("netns", "del", f"{TAG}probe", check=False)
    return None


class Hosts:
    """The three namespaces and their links; `run(host, role, *cmd)` starts a process on a host as a role."""

    def __init__(self, tmp):
        self.tmp, self.procs = tmp, []
        self.ns = {h: f"{TAG}{h}" for h in "ABC"}
        for ns in self.ns.values():
            _ip("netns", "add", ns)
            _ip("-n", ns, "link", "set", "lo", "up")
        for (h1, a1), (h2, a2), link in ((("A", "A"), ("B", "B1"), "1"), (("B", "B2"), ("C", "C"), "2")):
            e1, e2 = f"{TAG}{h1}{link}", f"{TAG}{h2}{link}"
            _ip("link", "add", e1, "type", "veth", "peer", "name", e2)
            for host, dev, addr in ((h1, e1, ADDR[a1]), (h2, e2, ADDR[a2])):
                _ip("link", "set", dev, "netns", self.ns[host])
                _ip("-n", self.ns[host], "addr", "add", f"{addr}/24", "dev", dev)
                _ip("-n", self.ns[host], "link", "set", dev, "up")
        self.secrets = tmp / "cluster"
        certs.make(self.secrets, list(ADDR.values()))

    def env(self, role: str | None, password: str | None = None) -> dict:
        env = {k: v for k, v in os.environ.items() if not k.startswith("HEXAPOD_ZENOH_")}
        env.update(PYTHONPATH=ROOT, PYTHONUNBUFFERED="1")
        if role:
            env.update(HEXAPOD_ZENOH_USER=role, HEXAPOD_ZENOH_CA=str(self.secrets / "ca.pem"))
            if password is None:
                env["HEXAPOD_ZENOH_PASSWORD_FILE"] = str(self.secrets / f"{role}.password")
            else:
                env["HEXAPOD_ZENOH_PASSWORD"] = password
        return env

    def run(self, host: str, role: str | None, *cmd: str, name: str, password: str | None = None):
        log = open(self.tmp / f"{name}.log", "w")
        p = subprocess.Popen(["ip", "netns", "exec", self.ns[host], sys.executable, *cmd], cwd=ROOT,
                             env=self.env(role, password), stdout=log, stderr=subprocess.STDOUT)
        p.name, p.log = name, self.tmp / f"{name}.log"
        self.procs.append(p)
        return p

    def router(self, host: str, listen: list[str], connect: list[str] = ()):
        args = [a for e in listen for a in ("--listen", f"tls/{e}:{PORT}")]
        args += [a for e in connect for a in ("--connect", f"tls/{e}:{PORT}")]
        p = self.run(host, None, "-m", "deploy.router", *args, "--users", str(self.secrets / "users.txt"),
                     "--tls", str(self.secrets), name=f"router_{host}")
        wait_for(p, "router listening", 30)
        return p

    def output(self) -> str:
        return "\n".join(f"== {p.name}\n{p.log.read_text()[-1500:]}" for p in self.procs)

    def close(self) -> None:
        for p in self.procs:
            if p.poll() is None:
                p.kill()
                p.wait(10)
        for ns in self.ns.values():
            _ip("netns", "del", ns, check=False)


def wait_for(p, text: str, timeout: float) -> str:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        out = p.log.read_text()
        if text in out:
            return out
        if p.poll() is not None:
            break
        time.sleep(0.2)
    raise AssertionError(f"{p.name}: no {text!r} in its output:\n{p.log.read_text()[-3000:]}")


PROBE = textwrap.dedent("""
    import json, sys, time
    from common.bus import open_session
    mode, endpoint = sys.argv[1], sys.argv[2]
    with open_session(endpoint) as bus:
        if mode == "listen":
            bus.subscriber("hexapod/aclprobe/**", lambda s: print(json.dumps(
                [str(s.key_expr), s.payload.to_bytes().decode()]), flush=True))
            print("listening", flush=True)
            time.sleep(float(sys.argv[3]))
        else:
            time.sleep(1.0)  # let the declarations of the other side reach this router
            for key, text in zip(sys.argv[3::2], sys.argv[4::2]):
                bus.put(key, text.encode())
            time.sleep(0.5)
            print("sent", flush=True)
""")


@pytest.fixture(scope="module")
def hosts(tmp_path_factory):
    why = _why_not()
    if why:
        pytest.skip(why)
    h = Hosts(tmp_path_factory.mktemp("multihost"))
    try:
        h.router("A", [ADDR["A"]])
        h.router("B", [ADDR["B1"], ADDR["B2"]], [ADDR["A"]])
        h.router("C", [ADDR["C"]], [ADDR["B2"]])
        yield h
    finally:
        h.close()


def test_training_runs_across_hosts_and_a_worker_joins_from_a_third(hosts, tmp_path):
    ep = {h: f"tls/{ADDR[a]}:{PORT}" for h, a in (("A", "A"), ("B", "B1"), ("C", "C"))}
    common = ["--run", RUN, "--env", "E1", "--piles", "600", "--feasibility", "tfm"]
    w0 = hosts.run("B", "worker", "-m", "feasibility_workers.worker", "--endpoint", ep["B"], "--run", RUN,
                   "--id", "w0", name="worker_w0")
    wait_for(w0, "ready", 60)
    learner = hosts.run("A", "learner", "-m", "learner.learner", "--endpoint", ep["A"], *common,
                        "--total-steps", "3072", "--frames-per-batch", "256", "--epochs", "1", "--mini-batch", "128",
                        "--logdir", str(tmp_path), "--name", "run", "--plan-every", "0", *SMALL_POLICY, name="learner")
    actor = hosts.run("A", "actor", "-m", "actors.actor", "--endpoint", ep["A"], *common, "--id", "a0",
                      "--envs", "4", "--segment", "16", "--max-episode-steps", "20", "--no-actor-certificate",
                      *SMALL_POLICY, name="actor_a0")
    try:
        # Joined mid-run: once the learner has trained on what the actor sent through w0.
        deadline = time.monotonic() + 240
        status = {}
        while time.monotonic() < deadline and not (status.get("learner") or {}).get("updates"):
            probe = hosts.run("A", "monitor", "-m", "deploy.status", "--endpoint", ep["A"], "--run", RUN,
                              "--once", "--json", "--gather", "2", name="status")
            assert probe.wait(60) == 0, probe.log.read_text()
            status = json.loads(probe.log.read_text().strip().splitlines()[-1])
        assert status["learner"]["updates"], hosts.output()
        assert status["workers"]["w0"]["alive"] and status["actors"]["a0"]["alive"], status
        w1 = hosts.run("C", "worker", "-m", "feasibility_workers.worker", "--endpoint", ep["C"], "--run", RUN,
                       "--id", "w1", name="worker_w1")
        assert learner.wait(300) == 0, hosts.output()
        assert "done" in learner.log.read_text()
        for p in (actor, w0, w1):
            p.send_signal(2)
        assert actor.wait(30) == 0 and w0.wait(30) == 0 and w1.wait(30) == 0, hosts.output()
        served = {p.name: int(wait_for(p, "stopped after", 5).rsplit("stopped after ", 1)[1].split()[0])
                  for p in (w0, w1)}
        assert served["worker_w0"] > 0 and served["worker_w1"] > 0, (served, hosts.output())
    finally:
        for p in (learner, actor, w0):
            if p.poll() is None:
                p.kill()


def test_wrong_password_cannot_connect(hosts):
    probe = hosts.run("C", "actor", "-c", "from common.bus import open_session; open_session('tls/%s:%d')"
                      % (ADDR["C"], PORT), name="wrong_password", password="not-the-password")
    assert probe.wait(60) != 0
    assert "cannot open a Zenoh client session" in probe.log.read_text()
    nologin = hosts.run("C", None, "-c", "from common.bus import open_session; open_session('tls/%s:%d')"
                        % (ADDR["C"], PORT), name="no_login")
    assert nologin.wait(60) != 0


def test_access_control_lets_only_the_learner_put_weights(hosts):
    """Across two router hops: an actor's put on a weights key is dropped; its rollout and the learner's
    weights go through (so the drop is the ACL's doing, not a broken path)."""
    listen = hosts.run("A", "actor", "-c", PROBE, "listen", f"tls/{ADDR['A']}:{PORT}", "12", name="acl_listen")
    wait_for(listen, "listening", 30)
    key = "hexapod/aclprobe/"
    rogue = hosts.run("C", "actor", "-c", PROBE, "put", f"tls/{ADDR['C']}:{PORT}",
                      key + "weights", "weights-from-an-actor", key + "rollouts/a9", "rollout-from-an-actor",
                      name="acl_actor")
    assert rogue.wait(60) == 0, rogue.log.read_text()
    real = hosts.run("C", "learner", "-c", PROBE, "put", f"tls/{ADDR['C']}:{PORT}",
                     key + "weights", "weights-from-the-learner", name="acl_learner")
    assert real.wait(60) == 0, real.log.read_text()
    assert listen.wait(60) == 0
    seen = [json.loads(line) for line in listen.log.read_text().splitlines() if line.startswith("[")]
    assert [key + "rollouts/a9", "rollout-from-an-actor"] in seen, seen
    assert [key + "weights", "weights-from-the-learner"] in seen, seen
    assert not any(text == "weights-from-an-actor" for _, text in seen), seen

"""`python -m deploy.local` end to end: a short tfm run (router in the launcher, learner, actor, two workers)
exits 0, leaves no process behind and writes the learner's and the pool's scalars; kill -9 of any child is healed
by a restart (the chaos test); SIGINT/SIGTERM stop everything in order with a final checkpoint and exit 0."""

from __future__ import annotations

import itertools
import json
import os
import re
import signal
import subprocess
import sys
import threading
import time

import pytest
import torch

from learner.metrics import read_scalars

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SMALL = ["--feasibility", "tfm", "--actors", "1", "--envs-per-actor", "4", "--segment", "16",
         "--frames-per-batch", "64", "--epochs", "1", "--mini-batch", "64", "--max-episode-steps", "20",
         "--set", "policy.init_selector_loc=-1.2", "policy.init_log_std=-1.6", "env.cramped_landing=0.25",
         "env.robot.box_count=2", "env.terrain.height_range=0.02", "--final-eval", "0"]
"""Tiny batches; a policy that steps onto the nearest piles, so that many proposals reach the NLP workers."""

LEARNER_TAGS = {"loss/policy", "loss/value", "train/acceptance", "train/episode_reward", "feasibility/ok",
                "ppo/kl_approx", "perf/learner_samples_s", "perf/env_steps_s", "rollout/policy_lag_mean",
                "rollout/policy_lag_max"}
POOL_TAGS = {"pool/workers_alive", "pool/busy_fraction", "perf/feasibility_requests_s", "pool/solve_p50_s",
             "pool/solve_p95_s", "pool/in_flight", "pool/retries", "pool/gave_up"}


class Launcher:
    """`python -m deploy.local ...` with its stdout collected on a thread."""

    def __init__(self, tmp_path, *args):
        self.logs = tmp_path / "run" / "logs"
        cmd = [sys.executable, "-m", "deploy.local", "--logdir", str(tmp_path), "--name", "run", *SMALL, *args]
        self.proc = subprocess.Popen(cmd, cwd=ROOT, env={**os.environ, "PYTHONPATH": ROOT}, stdout=subprocess.PIPE,
                                     stderr=subprocess.STDOUT, text=True, start_new_session=True)
        self.lines: list[str] = []
        self._reader = threading.Thread(target=lambda: self.lines.extend(iter(self.proc.stdout.readline, "")),
                                        daemon=True)
        self._reader.start()

    def wait_for(self, pattern: str, timeout: float, at_least: int | None = None, since: int = 0) -> re.Match:
        """The first output line from line `since` on matching `pattern` (whose group 1, if `at_least` is given,
        is ≥ at_least)."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            for line in self.lines[since:]:
                m = re.search(pattern, line)
                if m and (at_least is None or int(m.group(1)) >= at_least):
                    return m
            if self.proc.poll() is not None and not self._reader.is_alive():
                break
            time.sleep(0.2)
        pytest.fail(f"no line matching {pattern!r}:\n{self.output}")

    def pids(self) -> dict[str, int]:
        """name → pid of its latest process (started or restarted)."""
        return {m.group(1): int(m.group(2)) for line in self.lines
                for m in [re.search(r"(?:started|restarted) (.+) \(pid (\d+)[;)]", line)] if m}

    def wait(self, timeout: float) -> int:
        code = self.proc.wait(timeout)
        self._reader.join(5)
        return code

    def kill(self) -> None:
        """After a failure: SIGKILL the launcher's whole process group (its own session), so nothing is left."""
        try:
            os.killpg(self.proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        self.proc.wait()

    @property
    def output(self) -> str:
        """The launcher's output and the end of every child's log (for failure messages)."""
        logs = [f"== {f.name}\n" + f.read_text()[-1500:] for f in sorted(self.logs.glob("*.log"))] \
            if self.logs.exists() else []
        return "".join(self.lines)[-4000:] + "\n" + "\n".join(logs)


def gone(pid: int) -> bool:
    """Exited and reaped (a zombie still has its /proc entry)."""
    return not os.path.exists(f"/proc/{pid}")


def test_short_tfm_run_exits_cleanly_with_learner_and_pool_scalars(tmp_path):
    # --no-actor-certificate: every kinematically valid step travels to the pool (the workers certify it there).
    # 512 steps: with 256 a full-suite run once had no pool/solve_p50_s (no worker metrics window with served
    # requests reached the learner before its last update; workers report every 1 s)
    run = Launcher(tmp_path, "--workers", "2", "--total-steps", "512", "--no-actor-certificate",
                   "--final-eval", "2")
    try:
        code = run.wait(400)
        pids = run.pids()
        assert code == 0, run.output
        assert set(pids) == {"learner", "actor a0", "worker w0", "worker w1"}, run.output
        assert all(gone(p) for p in pids.values()), "no process left behind"
    finally:
        run.kill()
    printed = "".join(run.lines)
    assert "tensorboard --logdir" in printed and re.search(r"\[local\] upd +\d+ \| steps", printed), run.output
    tags = read_scalars(tmp_path / "run")
    missing = (LEARNER_TAGS | POOL_TAGS) - set(tags)
    assert not missing, f"missing {missing}; have {sorted(tags)}"
    assert [e.step for e in tags["loss/policy"]] == list(range(64, 513, 64))
    assert max(e.value for e in tags["pool/workers_alive"]) == 2
    assert max(e.value for e in tags["perf/feasibility_requests_s"]) > 0
    assert max(e.value for e in tags["tfm/certified_share"]) > 0.5  # the workers' certificate decided most
    assert "tfm/check_ms/certificate" in tags
    summary = json.loads((tmp_path / "run" / "local_summary.json").read_text())
    assert summary["exit_code"] == 0 and summary["learner_state"] == "done"
    assert all(c["exit_code"] == 0 for c in summary["children"].values()), summary["children"]
    assert set(summary["steady"]["cpu_s"]) == {"router", "learner", "actor", "worker"}
    state = torch.load(tmp_path / "run" / "checkpoint.pt", weights_only=True)
    assert state["counters"]["updates"] == 8 and state["extra"]["counters"]["env_steps"] == 512
    assert state["extra"]["env"] == {"cramped_landing": 0.25, "robot.box_count": 2,  # the switches it trained under
                                     "terrain.height_range": 0.02}
    held = summary["held_out"]  # the final policy on a held-out seed, printed beside the paper's row
    assert held["episodes"] == 2 and held["seed"] == 1 and 0.0 <= held["aggregate"]["ASR"] <= 1.0
    assert re.search(r"\[local\] held-out ASR \d\.\d\d \(paper 1\.00\)", run.output), run.output[-2000:]
    for w in ("w0", "w1"):  # the workers decide with the actors' robot
        assert "2 kinematic boxes per leg" in (tmp_path / "run" / "logs" / f"worker_{w}.log").read_text()


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", *args], cwd=ROOT, env={**os.environ, "PYTHONPATH": ROOT},
                          capture_output=True, text=True, timeout=120)


def _status(endpoint: str) -> dict:
    r = _cli("deploy.status", "--endpoint", endpoint, "--run", "run", "--once", "--json", "--gather", "2")
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)


def test_pool_is_resized_at_run_time_and_deploy_status_shows_it(tmp_path):
    """deploy.scale adds workers to a running deploy.local (they get requests) and removes them (each exits 0
    after what it holds, nothing dies or restarts); deploy.status reads the live run."""
    run = Launcher(tmp_path, "--workers", "1", "--total-steps", "1000000", "--no-actor-certificate")
    try:
        endpoint = run.wait_for(r"router on (\S+), run", 60).group(1)
        run.wait_for(r"\[local\] upd\s+(\d+)", 240, at_least=1)
        assert _cli("deploy.scale", "--endpoint", endpoint, "--run", "run", "--workers", "3").returncode == 0
        run.wait_for(r"started worker w2 \(pid", 60)
        deadline, st, learner = time.monotonic() + 120, {}, {}
        while time.monotonic() < deadline:
            st = _status(endpoint)
            w, learner = st["workers"], st["learner"] if st["learner"]["alive"] else learner
            if learner and all(w.get(i, {}).get("alive") and (w[i].get("served") or 0) > 0 for i in ("w0", "w1", "w2")):
                break
        assert st["totals"]["workers_alive"] == 3, st
        assert learner.get("updates", 0) >= 1 and st["actors"]["a0"]["alive"], st
        assert _cli("deploy.scale", "--endpoint", endpoint, "--run", "run", "--workers", "1").returncode == 0
        for wid in ("w1", "w2"):
            run.wait_for(rf"stopping worker {wid} \(scaled down\)", 30)
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and _status(endpoint)["totals"]["workers_alive"] != 1:
            pass
        logs = {wid: (run.logs / f"worker_{wid}.log").read_text() for wid in ("w1", "w2")}
        assert all("stopped after" in text for text in logs.values()), logs
        run.proc.send_signal(signal.SIGINT)
        assert run.wait(300) == 0, run.output
    finally:
        run.kill()
    assert not re.search(r"died|restarted", run.output.split("\n== ")[0]), run.output
    summary = json.loads((tmp_path / "run" / "local_summary.json").read_text())
    assert {n: c["exit_code"] for n, c in summary["children"].items() if c["role"] == "worker"} == \
        {"worker w0": 0, "worker w1": 0, "worker w2": 0}, summary["children"]
    assert summary["restarts"].get("worker", 0) == 0


WORKER_KILL_PERIOD = 5.0
"""Seconds between two worker kills of the chaos test (w0 and w1 in turn)."""


def worker_deaths(run: Launcher) -> int:
    return sum(bool(re.search(r"\[local\] worker w\d died \(exit -9\)", x)) for x in list(run.lines))


def test_kill_9_of_worker_actor_and_learner_is_healed(tmp_path):
    """Chaos: kill -9 a worker every ~5 s (w0 and w1 in turn) while the actor and then the learner are killed
    once each, each once the previous one is back and training again (the learner after two worker kills). Every one is restarted (the
    learner with --resume), the run still reaches --total-steps and exits 0; no segment is trained twice and the
    learner never trains more env steps than the actors shipped frames; the restarts reach local_summary.json
    and TensorBoard."""
    run = Launcher(tmp_path, "--workers", "2", "--total-steps", "4096", "--checkpoint-every", "2",
                   "--no-actor-certificate")
    stop = threading.Event()

    def kill_workers():
        for i in itertools.count():
            if stop.wait(WORKER_KILL_PERIOD):
                return
            try:
                os.kill(run.pids()[f"worker w{i % 2}"], signal.SIGKILL)
            except (KeyError, ProcessLookupError):  # not started yet, or already dead and reaped
                pass

    try:
        run.wait_for(r"\[local\] upd +(\d+) ", 240, at_least=2)
        threading.Thread(target=kill_workers, daemon=True).start()
        for name in ("actor a0", "learner"):
            if name == "learner":  # the learner last, once two workers have been killed and are back
                deadline = time.monotonic() + 60
                while worker_deaths(run) < 2 and time.monotonic() < deadline:
                    time.sleep(0.2)
            os.kill(run.pids()[name], signal.SIGKILL)
            run.wait_for(rf"\[local\] {name} died \(exit -9\)", 30)
            run.wait_for(rf"\[local\] restarted {name} \(pid", 30)
            since = len(run.lines)  # an update after the restart before the next kill
            last = int(run.wait_for(r"\[local\] upd +(\d+) ", 240, since=since).group(1))
            run.wait_for(r"\[local\] upd +(\d+) ", 240, at_least=last + 1, since=since)
        stop.set()  # the worker kills end with the learner's: the run finishes with what it has
        code = run.wait(300)
        assert code == 0, run.output
        assert all(gone(p) for p in run.pids().values()), "no process left behind"
    finally:
        stop.set()
        run.kill()
    summary = json.loads((tmp_path / "run" / "local_summary.json").read_text())
    assert summary["reason"] == "learner done" and summary["learner_state"] == "done", run.output
    deaths = worker_deaths(run)
    assert deaths >= 2, run.output
    restarts = summary["restarts"]
    assert (restarts["learner"], restarts["actor"]) == (1, 1), restarts
    assert deaths - 1 <= restarts["worker"] <= deaths, (restarts, deaths)  # the last may still be in its
    # backoff when the run ends
    assert summary["given_up"] == []
    ledger = summary["ledger"]
    assert ledger["duplicates"] == 0 and ledger["learner_incarnations"] == 2 and ledger["actor_incarnations"] == 2
    assert 4096 <= ledger["env_steps_trained"] <= ledger["frames_shipped"], ledger
    state = torch.load(tmp_path / "run" / "checkpoint.pt", weights_only=True)
    assert state["extra"]["counters"]["env_steps"] == ledger["env_steps_trained"]
    tags = read_scalars(tmp_path / "run")
    assert max(e.value for e in tags["supervision/restarts/learner"]) == 1
    assert max(e.value for e in tags["supervision/restarts/worker"]) >= 1


def test_children_die_with_a_killed_launcher(tmp_path):
    """SIGKILL of the launcher (no chance to clean up): every child still goes (PR_SET_PDEATHSIG → SIGTERM)."""
    run = Launcher(tmp_path, "--workers", "1", "--total-steps", "1000000")
    try:
        run.wait_for(r"\[local\] upd +(\d+) ", 240, at_least=1)
        pids = run.pids()
        run.proc.kill()
        run.proc.wait()
        deadline = time.monotonic() + 60
        while not all(gone(p) for p in pids.values()) and time.monotonic() < deadline:
            time.sleep(0.2)
        assert all(gone(p) for p in pids.values()), {n: gone(p) for n, p in pids.items()}
    finally:
        run.kill()


def test_ctrl_c_on_the_terminal_stops_in_order(tmp_path):
    """Ctrl-C signals the terminal's whole foreground group: the launcher alone handles it and stops its children
    in order, exit 0, the learner's final checkpoint written, nothing reported as dead."""
    run = Launcher(tmp_path, "--workers", "1", "--total-steps", "1000000", "--checkpoint-every", "1000")
    try:
        run.wait_for(r"\[local\] upd +(\d+) ", 240, at_least=1)
        pids = run.pids()
        os.killpg(run.proc.pid, signal.SIGINT)
        assert run.wait(300) == 0, run.output
        assert all(gone(p) for p in pids.values()), "no process left behind"
    finally:
        run.kill()
    assert "died" not in run.output.split("SIGINT")[-1], run.output
    summary = json.loads((tmp_path / "run" / "local_summary.json").read_text())
    assert summary["reason"] == "interrupted" and summary["learner_state"] == "stopped", run.output
    assert all(c["exit_code"] == 0 for c in summary["children"].values()), summary["children"]
    assert (tmp_path / "run" / "checkpoint.pt").exists()


def test_resume_under_other_mdp_switches_is_refused_before_anything_starts(tmp_path):
    """deploy.local --resume on a checkpoint trained under other `--set env.` switches (or an unreadable one)
    exits 2 naming the conflict, before the router or any child starts (not a learner restarted in a loop)."""
    from common.config import PolicyConfig, PPOConfig
    from learner.ppo import PPOLearner

    run = tmp_path / "run"
    run.mkdir()
    PPOLearner(PolicyConfig(), PPOConfig()).save(run / "checkpoint.pt", extra={"env": {"cramped_landing": 0.25}})
    r = _cli("deploy.local", "--logdir", str(tmp_path), "--name", "run", "--resume")
    assert r.returncode == 2 and "MDP switches {'cramped_landing': 0.25}" in r.stderr, r.stderr
    assert not (run / "logs").exists() and not (run / "run.json").exists()
    (run / "checkpoint.pt").write_bytes(b"not a checkpoint")
    r = _cli("deploy.local", "--logdir", str(tmp_path), "--name", "run", "--resume", "--set", "env.cramped_landing=0.25")
    assert r.returncode == 2 and "cannot read" in r.stderr, r.stderr


def test_planners_are_children_started_from_the_run_file(tmp_path):
    """--planners N adds N `deploy.planner` children (role "planner", ids p0…, the run's RunConfig file, logs
    beside the others), stopped with the workers; none by default. Built only: nothing is started."""
    from deploy import local

    a = local.parse_args(["--logdir", str(tmp_path), "--name", "run", "--workers", "1", "--planners", "2"])
    children = local.make_children(a, "run.json")
    planners = [c for c in children if c.role == "planner"]
    assert [c.name for c in planners] == ["planner p0", "planner p1"]
    assert planners[1].cmd == ["deploy.planner", "--run-config", "run.json", "--id", "p1"]
    assert planners[1].log_path == str(tmp_path / "run" / "logs" / "planner_p1.log")
    assert {c.role for c in children} == {"learner", "actor", "worker", "planner"}
    assert ("worker", "planner") in local.STOP_ORDER and set(local.STOP_TIMEOUT) == {c.role for c in children}
    none = local.make_children(local.parse_args(["--logdir", str(tmp_path), "--name", "run"]), "run.json")
    assert not any(c.role == "planner" for c in none)
    with pytest.raises(SystemExit):
        local.parse_args(["--logdir", str(tmp_path), "--planners", "-1"])

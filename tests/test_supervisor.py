"""deploy.supervisor with real child processes: a dead child is restarted after its backoff with the restart
arguments of its role, a slot over its budget is given up, an expected exit is left alone."""

from __future__ import annotations

import time

from deploy.procs import Child
from deploy.supervisor import RestartPolicy, Supervisor


def _until(sup, what, timeout=60.0):
    events, deadline = [], time.monotonic() + timeout
    while time.monotonic() < deadline:
        events += [e for _, e in sup.poll()]
        if what(events):
            return events
        time.sleep(0.05)
    raise AssertionError(f"only {events} in {timeout} s")


def test_a_crashing_child_is_restarted_then_given_up(tmp_path):
    """`python -m json.tool --bad-flag` exits 2 at once: two restarts (budget 2), then the slot is given up."""
    c = Child("w0", "worker", ["json.tool", "--bad-flag"], str(tmp_path / "w0.log")).start()
    sup = Supervisor([c], RestartPolicy(budget=2, backoff_s=0.2), restart_args={"worker": ["--resume"]})
    t0 = time.monotonic()
    events = _until(sup, lambda ev: "gave_up" in ev)
    assert events == ["died", "restarted", "died", "restarted", "died", "gave_up"]
    assert time.monotonic() - t0 >= 0.2 + 0.4, "backoff 0.2 s, then doubled"
    assert sup.given_up() == ["w0"] and sup.restarts() == {"w0": 2} and sup.restarts_by_role() == {"worker": 2}
    assert len(set(c.pids)) == 3 and c.cmd.count("--resume") == 1, c.cmd
    assert not sup.pending("worker")
    assert "unrecognized arguments: --bad-flag" in (tmp_path / "w0.log").read_text()


def test_an_expected_exit_is_not_a_death(tmp_path):
    c = Child("learner", "learner", ["json.tool", "--help"], str(tmp_path / "l.log")).start()
    sup = Supervisor([c], RestartPolicy(backoff_s=0.0), expected_exit=lambda ch: ch.returncode == 0)
    c.popen.wait()
    assert sup.poll() == [] and sup.restarts() == {"learner": 0} and not sup.pending("learner")


def test_a_retired_child_is_neither_restarted_nor_dead_and_added_ones_are_watched(tmp_path):
    """Scaling the pool: a child stopped on purpose stays stopped; one added at run time is supervised."""
    old = Child("w0", "worker", ["json.tool", "--bad-flag"], str(tmp_path / "w0.log")).start()
    sup = Supervisor([old], RestartPolicy(backoff_s=0.0))
    sup.retire(old)
    old.popen.wait()
    assert sup.poll() == [] and sup.restarts() == {"w0": 0} and sup.active("worker") == []
    new = Child("w1", "worker", ["json.tool", "--bad-flag"], str(tmp_path / "w1.log")).start()
    sup.add(new)
    assert sup.active("worker") == [new]
    assert _until(sup, lambda ev: "restarted" in ev)[:2] == ["died", "restarted"]
    assert sup.restarts() == {"w0": 0, "w1": 1}

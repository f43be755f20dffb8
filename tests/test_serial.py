"""`python -m deploy.serial` end to end: a short kinematic run writes the TensorBoard scalars and a checkpoint,
--resume continues it, Ctrl-C saves."""

import os
import signal
import subprocess
import sys
import time

import pytest
import torch

from learner.metrics import read_scalars

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

EXPECTED_TAGS = {
    "train/episode_reward",
    "train/success_rate",
    "train/episode_length",
    "train/aes",
    "train/acceptance",
    "feasibility/ok",
    "feasibility/kinematic_end",
    "loss/policy",
    "loss/value",
    "loss/entropy",
    "ppo/kl_approx",
    "ppo/clip_fraction",
    "ppo/grad_norm_actor",
    "ppo/grad_norm_critic",
    "perf/env_steps_s",
    "perf/learner_samples_s",
}


def serial(logdir, *extra, timeout=240):
    cmd = [sys.executable, "-m", "deploy.serial", "--feasibility", "kinematic", "--logdir", str(logdir),
           "--name", "smoke", "--num-envs", "2", "--frames-per-batch", "128", "--epochs", "1",
           "--mini-batch", "64", "--max-episode-steps", "40", "--threads", "1", *extra]
    env = {**os.environ, "PYTHONPATH": ROOT}
    return subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=timeout)


def counters(run_dir):
    state = torch.load(os.path.join(run_dir, "checkpoint.pt"), weights_only=True)
    return state["counters"]["updates"], state["extra"]["counters"]["env_steps"]


def test_smoke_run_writes_scalars_and_resumes(tmp_path):
    r = serial(tmp_path, "--total-steps", "384")
    assert r.returncode == 0, r.stderr[-3000:]
    assert "[serial] upd    3" in r.stdout and "ETA" in r.stdout
    run_dir = tmp_path / "smoke"
    tags = read_scalars(run_dir)
    missing = EXPECTED_TAGS - set(tags)
    assert not missing, f"missing {missing}; have {sorted(tags)}"
    assert [e.step for e in tags["loss/policy"]] == [128, 256, 384]
    assert counters(run_dir) == (3, 384)

    r = serial(tmp_path, "--total-steps", "512", "--resume")
    assert r.returncode == 0, r.stderr[-3000:]
    assert "resumed" in r.stdout and "[serial] upd    4" in r.stdout
    assert counters(run_dir) == (4, 512)
    steps = sorted(e.step for e in read_scalars(run_dir)["loss/policy"])
    assert steps == [128, 256, 384, 512]


@pytest.mark.skipif(sys.platform == "win32", reason="SIGINT semantics")
def test_ctrl_c_saves_checkpoint(tmp_path):
    cmd = [sys.executable, "-m", "deploy.serial", "--feasibility", "kinematic", "--logdir", str(tmp_path),
           "--name", "smoke", "--num-envs", "2", "--frames-per-batch", "64", "--epochs", "1", "--mini-batch", "64",
           "--threads", "1", "--total-steps", "1000000"]
    p = subprocess.Popen(cmd, cwd=ROOT, env={**os.environ, "PYTHONPATH": ROOT}, stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.time() + 180
        while time.time() < deadline:
            line = p.stdout.readline()
            if "[serial] upd    2" in line:
                break
        else:
            pytest.fail("no progress line")
        p.send_signal(signal.SIGINT)
        out, err = p.communicate(timeout=120)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    assert p.returncode == 0, err[-3000:]
    updates, steps = counters(tmp_path / "smoke")
    assert updates >= 2 and steps == 64 * updates

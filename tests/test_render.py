"""Plan pictures: the CLI writes a PNG and a JSON summary, for a baseline and for a PPO checkpoint."""

import json

import pytest

from actors import render
from learner.ppo import PPOLearner


def _png(path) -> bool:
    return path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_random_policy_picture(tmp_path, capsys):
    out = tmp_path / "plan.png"
    assert render.main(["--env", "E3", "--piles", "400", "--seed", "3", "--steps", "12", "--out", str(out)]) == 0
    info = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert _png(out) and info["steps"] == 12 and sum(info["reasons"].values()) == 12


@pytest.mark.parametrize("deterministic", [False, True])
def test_checkpoint_policy_picture(tmp_path, capsys, deterministic):
    ckpt = tmp_path / "checkpoint.pt"
    PPOLearner().save(ckpt)
    out = tmp_path / "plan.png"
    argv = ["--env", "E1", "--seed", "1", "--steps", "5", "--feasibility", "kinematic", "--policy", str(ckpt),
            "--out", str(out)] + (["--deterministic"] if deterministic else [])
    assert render.main(argv) == 0
    info = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert _png(out) and info["steps"] == 5

"""PPO learner: one update, exact save/resume, batch layouts, weight export, checkpoint atomicity."""

import os

import pytest
import torch

from common.config import PolicyConfig, PPOConfig
from common.policy import action_distribution_params, make_actor
from learner.ppo import PPOLearner, count_fields
from learner.synthetic import synthetic_batch

POL = PolicyConfig(gat_dim=16, trunk_cells=(64, 64, 64), fc4_cells=64)
PPO = PPOConfig(ppo_epochs=2, mini_batch_size=32, seed=3, total_frames=10_000)


def small_batch(seed, actor=None):
    return synthetic_batch(n_envs=2, T=48, episodes_per_env=2, n_piles=50, max_piles=64, seed=seed, actor=actor)


@pytest.fixture(scope="module")
def batches():
    """Two batches collected by a behaviour policy (its own weights), fixed for every test of the module."""
    torch.manual_seed(99)
    behaviour = make_actor(POL)
    return small_batch(1, behaviour), small_batch(2, behaviour)


def params(learner):
    return torch.cat([p.detach().flatten() for p in [*learner.actor.parameters(), *learner.critic.parameters()]])


def test_one_update_changes_parameters_and_gives_finite_losses(batches):
    b, _ = batches
    assert b.batch_size == (2, 48) and count_fields(b) == 4
    learner = PPOLearner(POL, PPO)
    before = params(learner).clone()
    keys = set(b.keys(True, True))
    stats = learner.update(b)
    after = params(learner)
    assert set(b.keys(True, True)) == keys and b["next", "knn"].dtype == torch.int64  # the input is not modified
    assert not torch.equal(before, after)
    for k in ("loss_objective", "loss_critic", "loss_entropy", "entropy", "kl_approx", "clip_fraction",
              "grad_norm_actor", "grad_norm_critic", "samples_s"):
        assert k in stats and torch.isfinite(torch.tensor(stats[k])), k
    assert stats["grad_steps"] == PPO.ppo_epochs * 3  # 96 frames / 32
    assert learner.updates == 1 and learner.frames == 96
    assert stats["lr"] == pytest.approx(PPO.lr)  # annealing starts at the full rate
    assert learner.update(b)["lr"] == pytest.approx(PPO.lr * (1 - 96 / PPO.total_frames))


def test_flat_single_row_batch(batches):
    b, _ = batches
    learner = PPOLearner(POL, PPO)
    stats = learner.update(b[0])  # [T]: one environment's consecutive steps
    assert stats["frames"] == 48


def test_missing_keys_rejected(batches):
    b, _ = batches
    with pytest.raises(KeyError, match="action_log_prob"):
        PPOLearner(POL, PPO).update(b.exclude("action_log_prob"))


def test_resume_equals_uninterrupted(batches, tmp_path):
    b1, b2 = batches
    ref = PPOLearner(POL, PPO)
    ref.update(b1)
    s_ref = ref.update(b2)

    first = PPOLearner(POL, PPO)
    first.update(b1)
    path = tmp_path / "ckpt" / "checkpoint.pt"
    first.save(path, extra={"counters": {"env_steps": 96}})
    assert not [f for f in os.listdir(path.parent) if ".tmp" in f]
    # disturb every RNG the update could use, as a new process would have them
    torch.manual_seed(12345)
    import random

    import numpy as np

    random.seed(1)
    np.random.seed(1)
    resumed, extra = PPOLearner.from_checkpoint(path)
    assert extra == {"counters": {"env_steps": 96}}
    assert resumed.updates == 1 and resumed.frames == 96
    s_res = resumed.update(b2)
    torch.testing.assert_close(params(resumed), params(ref), atol=1e-6, rtol=0)
    for k in ("loss_objective", "loss_critic", "entropy", "kl_approx", "clip_fraction"):
        assert s_res[k] == pytest.approx(s_ref[k], abs=1e-6), k
    # an existing learner resumes too
    other = PPOLearner(POL, PPO)
    other.load(path)
    other.update(b2)
    torch.testing.assert_close(params(other), params(ref), atol=1e-6, rtol=0)


def test_load_rejects_other_architecture(batches, tmp_path):
    learner = PPOLearner(POL, PPO)
    learner.save(tmp_path / "c.pt")
    with pytest.raises(ValueError, match="policy config"):
        PPOLearner(PolicyConfig(), PPO).load(tmp_path / "c.pt")


def test_exported_weights_reproduce_the_learner_policy(batches):
    b, _ = batches
    learner = PPOLearner(POL, PPO)
    learner.update(b)
    w = learner.export_weights()
    actor = make_actor(POL)
    from common.policy import load_actor_weights

    assert load_actor_weights(actor, w) == learner.version == 1
    td = b[0, :5]
    torch.testing.assert_close(
        action_distribution_params(actor, td)[0], action_distribution_params(learner.actor, td)[0]
    )


def test_a_resumed_run_keeps_the_mdp_switches_it_trained_under(tmp_path):
    """open_run: --resume continues a checkpoint only under the `--set env.` switches it was trained with (they
    are in its extra and in config.json); other switches are refused with both named, not mixed into one run."""
    import dataclasses
    import json

    from common.config import RunConfig
    from learner.ppo import open_run

    base = RunConfig(overrides=("env.cramped_landing=0.25",))
    rc = dataclasses.replace(base, train=dataclasses.replace(base.train, resume=True))
    learner, _ = open_run(rc, str(tmp_path), "test")
    assert json.loads((tmp_path / "config.json").read_text())["env"] == {"cramped_landing": 0.25}
    learner.save(tmp_path / "checkpoint.pt", extra={"counters": {"env_steps": 7}, "env": rc.env_switches()})
    _, counters = open_run(rc, str(tmp_path), "test")
    assert counters["env_steps"] == 7 and counters["run"] == 1
    for other in ((), ("env.cramped_landing=0",)):
        with pytest.raises(ValueError, match="cramped_landing"):
            open_run(dataclasses.replace(rc, overrides=other), str(tmp_path), "test")


def test_values_reuse_the_next_frames_value_exactly_where_the_observation_is_the_same(batches):
    """`_values` takes V(s_{t+1}) from the next frame's V(s_t) wherever ("next", obs) at t is that frame's obs
    (within an episode), and runs the critic on the rest (episode ends, each row's last frame, a row that is not
    consecutive): the values equal the critic's on every ("next", obs) directly."""
    from common.policy import OBS_KEYS

    b, _ = batches
    learner = PPOLearner(POL, PPO)
    data = learner._prepare(b)
    data.set("proprio", data["proprio"].clone())  # _prepare's copy shares the fixture's tensors
    data["proprio"][1, 10] += 1.0  # row 1 is not consecutive at 9 → 10
    reuse = learner._next_at_root(data)
    done = data["next", "done"].squeeze(-1)
    assert not reuse[:, -1].any() and not (reuse & done).any() and not reuse[1, 9]
    assert reuse.sum() == data.numel() - done.sum() - 2 - 1 + done[:, -1].sum()
    with torch.no_grad():
        learner._values(data)
        nxt = data["next"]
        direct = learner.critic.module(*(nxt.get(k) for k in OBS_KEYS))
    torch.testing.assert_close(nxt["state_value"], direct, atol=1e-5, rtol=0)

"""deploy.evaluate: the metric functions on episodes whose answers are known by hand, and the CLI on a checkpoint."""

import itertools
import json
import math
import os

import numpy as np
import pytest

from actors.episode import record_episode
from actors.mdp import PileMDP
from common.config import EnvConfig
from common.transition import FeasibilityResult, Reason
from deploy import evaluate as ev


def accept(request):
    return FeasibilityResult(True, Reason.OK)


def reject(request):
    return FeasibilityResult(False, Reason.KINEMATIC_END)


def alternating():
    """Feasible on the 1st, 3rd, ... call; dynamics-infeasible on the others."""
    calls = itertools.count()

    def check(request):
        ok = next(calls) % 2 == 0
        return FeasibilityResult(ok, Reason.OK if ok else Reason.DYNAMICS)

    return check


def straight(obs, state):
    """Full-length CoM steps (max_dcom_xy) straight at the target centre, no height or attitude change."""
    to_target = state.episode.target - state.com[:2]
    a = np.zeros(8)
    a[:2] = to_target / np.linalg.norm(to_target)
    a[5:] = -1.0
    return a


SHIPPED = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "checkpoints")


@pytest.fixture(scope="module")
def checkpoint():
    """The shipped E1 policy trained with the TFM (deploy.ship wrote it without optimizer state)."""
    return os.path.join(SHIPPED, "E1_tfm", "checkpoint.pt")


@pytest.fixture(scope="module")
def walk():
    """(cfg, D, n, rows): the straight walk with an always-accept checker reaches the target area after
    n = ceil((D - radius) / step) steps, D the start–target distance (full steps: no stance or reach projection,
    swings unchecked: some of these blind full steps have no clear swing path)."""
    cfg = EnvConfig(kind="E1", n_piles=400, stance_projection=False, reach_projection=False, swing_path=False)
    mdp = PileMDP(cfg)
    state = mdp.reset(ev.episode_seed(0, 0))
    d, step = state.episode.start_target_dist, cfg.max_dcom_xy
    frac = (d - cfg.target_radius) / step
    assert abs(frac - round(frac)) > 1e-3  # no tie at the target edge
    records = record_episode(mdp, state, straight, accept)
    return cfg, d, math.ceil(frac), ev.episode_metrics(records, full_check=alternating())


@pytest.fixture(scope="module")
def stuck():
    """Every proposal rejected for the kinematics: 7 steps (the cap), the state never moves."""
    cfg = EnvConfig(kind="E1", n_piles=400, max_steps=7)
    mdp = PileMDP(cfg)
    records = record_episode(mdp, mdp.reset(ev.episode_seed(0, 1)), straight, reject)
    return cfg, ev.episode_metrics(records, full_check=accept)


def test_straight_walk_by_hand(walk):
    cfg, d, n, row = walk
    step = cfg.max_dcom_xy
    # eq. (5) after the k-th step: -(remaining / D)^2, plus the goal bonus at the last one
    reward = sum(-(((d - k * step) / d) ** 2) for k in range(1, n + 1)) + cfg.reward_goal
    assert (row["steps"], row["accepted"], row["success"]) == (n, n, True)
    assert row["reward"] == pytest.approx(reward, rel=1e-6)
    assert row["start_target_mm"] == pytest.approx(d * 1e3)
    assert row["aes"] == pytest.approx(n / (d * 1e3))
    assert row["final_dist_mm"] == pytest.approx((d - n * step) * 1e3, abs=1e-3)
    assert row["reasons"] == {"ok": n}
    assert (row["outcome"], row["stuck_reason"]) == ("success", None)
    assert row["repaired"] == 0  # reach projection off
    # the alternating full check passes the 1st, 3rd, ... accepted transition
    assert (row["tfm_checked"], row["tfm_feasible"]) == (n, math.ceil(n / 2))
    assert row["tfm_reasons"] == ({"dynamics": n // 2} if n > 1 else {})


def test_rejected_episode_by_hand(stuck):
    cfg, row = stuck
    assert (row["steps"], row["accepted"], row["success"]) == (7, 0, False)
    assert row["reward"] == pytest.approx(7 * (cfg.reward_kinematic - 1.0))  # distance term stays -1
    assert row["reasons"] == {"kinematic_end": 7}
    assert (row["outcome"], row["stuck_reason"], row["stuck_from"]) == ("stuck", "kinematic_end", 0)
    assert (row["tfm_checked"], row["tfm_feasible"]) == (0, 0)


def test_stepping_in_place_until_the_cap_is_stalled_not_wandering():
    """A policy that never asks the body to move has every step accepted and reaches the cap where it started:
    "stalled" (the last STUCK_RUN steps in place); one that moves a little in the last steps is "wandering"."""
    cfg = EnvConfig(kind="E1", n_piles=600, max_steps=ev.STUCK_RUN + 5)
    mdp = PileMDP(cfg)
    still = lambda obs, state: np.array([0, 0, 0, 0, 0, -1, -1, -1.0])  # noqa: E731
    records = record_episode(mdp, mdp.reset(ev.episode_seed(0, 2)), still, accept)
    row = ev.episode_metrics(records)
    assert (row["steps"], row["accepted"], row["success"]) == (cfg.max_steps, cfg.max_steps, False)
    assert (row["outcome"], row["stuck_from"]) == ("stalled", 5)
    late = lambda obs, state: still(obs, state) if state.step < cfg.max_steps - 3 else straight(obs, state)  # noqa: E731
    records = record_episode(mdp, mdp.reset(ev.episode_seed(0, 2)), late, accept)
    assert ev.episode_metrics(records)["outcome"] == "wandering"


def test_aggregate_by_hand(walk, stuck):
    _, _, n, w = walk
    _, s = stuck
    agg = ev.aggregate([w, s])
    total = n + 7
    assert agg["episodes"] == 2 and agg["ASR"] == 0.5
    assert agg["AER"] == pytest.approx((w["reward"] + s["reward"]) / 2)
    assert agg["AES"] == pytest.approx((w["aes"] + s["aes"]) / 2)
    assert agg["AES_success"] == pytest.approx(w["aes"])
    assert agg["mean_steps"] == total / 2
    assert agg["acceptance"] == pytest.approx(n / total)
    assert agg["reasons"] == pytest.approx({"kinematic_end": 7 / total, "ok": n / total})
    assert agg["outcomes"] == {"success": 0.5, "stuck": 0.5, "stalled": 0.0, "boundary": 0.0, "wandering": 0.0}
    assert agg["stuck_reasons"] == {"kinematic_end": 1}
    assert agg["ATR"] == pytest.approx(math.ceil(n / 2) / n)  # pooled over accepted transitions
    assert agg["ATR_episode"] == (0.0 if n > 1 else 1.0)
    # without a full check (TFM-evaluated policies) ATR is undefined
    plain = [{**r, "tfm_checked": None, "tfm_feasible": None} for r in (w, s)]
    assert ev.aggregate(plain)["ATR"] is None and ev.aggregate(plain)["ATR_episode"] is None
    assert ev.aggregate([s])["AES_success"] is None


KEYS = {"episodes", "AER", "AES", "AES_success", "ASR", "ATR", "mean_steps", "acceptance", "reasons"}


def test_cli_writes_results(checkpoint, tmp_path, capsys):
    out = tmp_path / "results.json"
    argv = ["--checkpoint", os.path.dirname(checkpoint), "--env", "E1", "--piles", "400", "--episodes", "3", "--seed", "3",
            "--feasibility", "kinematic", "--workers", "1", "--max-steps", "6", "--out", str(out)]
    assert ev.main(argv) == 0
    captured = capsys.readouterr()
    agg = json.loads(captured.out.strip().splitlines()[-1])
    data = json.loads(out.read_text())
    assert KEYS <= set(agg) and data["aggregate"] == agg and agg["episodes"] == 3
    assert [r["reset_seed"] for r in data["episodes"]] == [ev.episode_seed(3, i) for i in range(3)]
    assert all(r["steps"] <= 6 and r["tfm_checked"] == r["accepted"] for r in data["episodes"])
    assert agg["ATR"] is None or 0.0 <= agg["ATR"] <= 1.0
    assert data["config"]["feasibility"] == "kinematic" and data["config"]["max_steps"] == 6
    assert data["config"]["checkpoint"] == os.path.abspath(checkpoint)  # the directory resolved to its file
    assert sum(agg["outcomes"].values()) == pytest.approx(1.0) and set(agg["outcomes"]) == set(ev.OUTCOMES)
    assert all(r["outcome"] in ev.OUTCOMES for r in data["episodes"])
    assert "3/3 episodes" in captured.err


def test_pool_matches_in_process(checkpoint):
    """One spawned worker (the pool path) gives the same episodes as the in-process loop."""
    kw = dict(checkpoint=checkpoint, env="E4", piles=600, episodes=2, seed=5, feasibility="tfm", workers=1,
              max_steps=5, progress=False)
    pooled, local = ev.evaluate(**kw, pool=True), ev.evaluate(**kw, pool=False)

    def strip(rows):
        return [{k: v for k, v in r.items() if k != "wall_s"} for r in rows]

    assert strip(pooled["episodes"]) == strip(local["episodes"])
    assert pooled["aggregate"] == local["aggregate"] and pooled["aggregate"]["ATR"] is None


def test_bad_input_exits_2(checkpoint, tmp_path, capsys):
    out = str(tmp_path / "r.json")
    assert ev.main(["--checkpoint", str(tmp_path / "missing.pt"), "--env", "E1", "--out", out]) == 2
    assert "checkpoint not found" in capsys.readouterr().err
    assert ev.main(["--checkpoint", str(tmp_path), "--env", "E1", "--out", out]) == 2
    assert "directory without checkpoint.pt" in capsys.readouterr().err
    (tmp_path / "junk.pt").write_text("not a checkpoint")
    assert ev.main(["--checkpoint", str(tmp_path / "junk.pt"), "--env", "E1", "--out", out]) == 2
    assert "not a readable PPO checkpoint" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        ev.main(["--checkpoint", checkpoint, "--env", "E9", "--out", out])
    assert exc.value.code == 2 and "invalid choice" in capsys.readouterr().err


def test_shipped_e1_policy_walks(checkpoint):
    """The shipped E1 policy, deterministic, reaches targets an untrained one never does (measured: 5 of these
    8; the kinematic model, which decides like the TFM here without its wall-clock cap, keeps the test exact)."""
    agg = ev.evaluate(checkpoint, "E1", 600, episodes=8, seed=7, feasibility="kinematic", workers=1,
                      progress=False)["aggregate"]
    assert agg["ASR"] >= 3 / 8 and agg["mean_final_dist_mm"] < 300, agg


def test_ship_keeps_the_policy(tmp_path):
    """deploy.ship drops the optimizer state only: the slim checkpoint acts exactly like the run's."""
    from deploy.ship import ship
    from learner.ppo import PPOLearner

    run = tmp_path / "run"
    PPOLearner().save(run / "checkpoint.pt", extra={"counters": {"env_steps": 123, "wall": 4.5}})
    (run / "config.json").write_text("{}")
    info = ship(str(run), str(tmp_path / "shipped"))
    assert info["env_steps"] == 123 and (tmp_path / "shipped" / "curves.png").is_file()
    kw = dict(env="E1", piles=400, episodes=2, seed=2, feasibility="kinematic", workers=1, max_steps=8,
              progress=False)
    full = ev.evaluate(str(run / "checkpoint.pt"), **kw)["episodes"]
    slim = ev.evaluate(str(tmp_path / "shipped" / "checkpoint.pt"), **kw)["episodes"]
    assert [r["reward"] for r in full] == [r["reward"] for r in slim]


def test_table2_prints_the_failure_taxonomy(checkpoint, tmp_path):
    """deploy.table2 on a root holding only E1 with TFM: its three cells evaluated, the taxonomy table filled
    for them, every other cell "—" with a note."""
    from deploy import table2

    os.makedirs(tmp_path / "E1_tfm")
    os.symlink(checkpoint, tmp_path / "E1_tfm" / "checkpoint.pt")
    result = table2.run_grid(str(tmp_path), episodes=2, seed=4, workers=1, max_steps=5)
    md = table2.markdown(result)
    done = [c for c in result["cells"] if c["ours"] is not None]
    assert [(c["env"], c["piles"]) for c in done] == [("E1", 600), ("E1", 500), ("E1", 400)]
    taxonomy = md.split("## Failure taxonomy")[1].split("## E4")[0]
    row = next(line for line in taxonomy.splitlines() if line.startswith("| 400 |")).split("|")
    assert row[2].split()[0] in ev.OUTCOMES and "%" in row[2]  # E1 with TFM
    assert row[3].strip() == "—"  # E1 without TFM: no checkpoint here
    assert any("E2 without TFM: no checkpoint" in n for n in result["notes"])
    listed = next(line for line in md.split("## MDP switches")[1].splitlines()
                  if line.startswith(f"| `{tmp_path / 'E1_tfm' / 'checkpoint.pt'}` |"))
    trained = ev.mdp_switches(checkpoint)  # the shipped policy's own, listed for its column
    assert all(f"{k}={v}" in listed for k, v in trained.items()) and (trained or "defaults" in listed)


def test_the_mdp_switches_a_checkpoint_trained_under_apply_and_set_overrides_them(checkpoint, tmp_path):
    """A checkpoint keeps the `--set env.` switches of its run (extra["env"]); evaluation builds its MDP with them
    (a policy is judged in the MDP it learned in), `--set env.FIELD=VALUE` overrides one for an A/B, and the
    result's config says which were used. A checkpoint saved before switches were kept evaluates with the
    defaults."""
    from common import checkpoint as ckpt

    state = ckpt.load(checkpoint)
    state["extra"] = {k: v for k, v in (state.get("extra") or {}).items() if k != "env"}  # as saved before
    old = str(tmp_path / "old.pt")
    ckpt.save_atomic(state, old)
    assert ev.mdp_switches(old) == {} and ev.build_context(old, "E1", 400, "kinematic", 300)["mdp"].robot.n_boxes == 1
    state["extra"] = {**state.get("extra", {}),
                      "env": {"count_stalls": False, "cramped_landing": 0.25, "robot.box_count": 2}}
    path = str(tmp_path / "switched.pt")
    ckpt.save_atomic(state, path)
    ctx = ev.build_context(path, "E1", 400, "kinematic", 300)
    assert (ctx["mdp"].cfg.count_stalls, ctx["mdp"].cfg.cramped_landing) == (False, 0.25)
    assert ctx["mdp"].robot.n_boxes == 2 and ctx["full_check"].__self__.robot.n_boxes == 2  # one robot for all
    out = tmp_path / "r.json"
    assert ev.main(["--checkpoint", path, "--env", "E1", "--piles", "400", "--episodes", "1", "--workers", "1",
                    "--feasibility", "kinematic", "--quiet", "--out", str(out), "--set", "env.cramped_landing=0"]) == 0
    assert json.loads(out.read_text())["config"]["mdp_switches"] == {"count_stalls": False, "cramped_landing": 0.0,
                                                                     "robot.box_count": 2}


def test_legs_reports_each_policy_in_the_mode_it_was_trained(tmp_path, capsys):
    """deploy.legs (Fig. 6): each checkpoint walks the same episodes decided the way it was trained; every stance
    foot of an accepted state has its coxa angle within the joint's ±45°; the picture and JSON are written."""
    from deploy import legs

    out_json, out_png = tmp_path / "legs.json", tmp_path / "legs.png"
    argv = ["--checkpoint", os.path.join(SHIPPED, "E3_tfm"), os.path.join(SHIPPED, "E3_kinematic"), "--env", "E3",
            "--episodes", "1", "--seed", "4", "--out-json", str(out_json), "--out-png", str(out_png)]
    assert legs.main(argv) == 0
    data = json.loads(out_json.read_text())
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1]) == data
    pol = data["policies"]
    assert [p["feasibility"] for p in pol.values()] == ["tfm", "kinematic"]
    for p in pol.values():
        assert sorted(p["legs"]) == ["1", "2", "3", "4", "5", "6"]
        for leg in p["legs"].values():
            assert leg["samples"] > 0 and leg["coxa_out_of_range"] == 0 and leg["coxa_deg_max_abs"] <= 45.0 + 1e-6
    assert out_png.stat().st_size > 10_000
    assert legs.main(["--checkpoint", str(tmp_path / "missing.pt")]) == 2


def test_table2_piles_rows(checkpoint, tmp_path, capsys):
    """deploy.table2 --piles 600 evaluates and prints the Np 600 row only; a density outside the paper's grid is
    refused before anything runs."""
    from deploy import table2

    os.makedirs(tmp_path / "E1_tfm")
    os.symlink(checkpoint, tmp_path / "E1_tfm" / "checkpoint.pt")
    out = ["--out-md", str(tmp_path / "t.md"), "--out-json", str(tmp_path / "t.json")]
    assert table2.main(["--checkpoints", str(tmp_path), "--episodes", "1", "--max-steps", "3", "--workers", "1",
                        "--piles", "600", *out]) == 0
    result = json.loads((tmp_path / "t.json").read_text())
    assert [(c["env"], c["piles"]) for c in result["cells"] if c["ours"] is not None] == [("E1", 600)]
    rows = [line.split("|")[1].strip() for line in (tmp_path / "t.md").read_text().split("## Failure")[0].splitlines()
            if line.startswith("| ") and line.split("|")[1].strip().isdigit()]
    assert rows == ["600"]
    capsys.readouterr()
    with pytest.raises(SystemExit):
        table2.main(["--checkpoints", str(tmp_path), "--piles", "700", *out])
    assert "--piles must list values among 600,500,400" in capsys.readouterr().err


def test_warmstart_scales_the_body_moves_only(tmp_path):
    """deploy.warmstart: the new run's policy has the ΔCoM x, y pre-tanh means of the source times the factor
    and the set exploration σ there; every other mean (z, attitude, the foothold selectors fed by O1 through FC4)
    and σ are the source's. An existing run is not overwritten without --force."""
    import torch
    from tensordict import TensorDict

    from common.policy import action_distribution_params, load_checkpoint_actor
    from deploy import warmstart

    src = os.path.join(SHIPPED, "E1_tfm")
    assert warmstart.main(["--from", src, "--to", str(tmp_path / "run"), "--move-scale", "0.1",
                           "--log-std-xy", "-2.3"]) == 0
    mdp = PileMDP(EnvConfig(kind="E1", n_piles=400))
    obs = [mdp.observe(mdp.reset(s)) for s in range(3)]
    td = TensorDict({k: torch.from_numpy(np.stack([o[k] for o in obs])) for k in obs[0]}, batch_size=[3])
    before = action_distribution_params(load_checkpoint_actor(os.path.join(src, "checkpoint.pt")), td)
    after = action_distribution_params(load_checkpoint_actor(str(tmp_path / "run" / "checkpoint.pt")), td)
    with torch.no_grad():
        assert torch.allclose(after[0][:, :2], 0.1 * before[0][:, :2], atol=1e-6)
        assert torch.allclose(after[0][:, 2:], before[0][:, 2:], atol=1e-5)
        assert torch.allclose(after[1][:, :2], torch.full((3, 2), float(np.exp(-2.3))), atol=1e-6)
        assert torch.equal(after[1][:, 2:], before[1][:, 2:])
    assert warmstart.main(["--from", src, "--to", str(tmp_path / "run"), "--move-scale", "0.5"]) == 2
    with pytest.raises(SystemExit):
        warmstart.main(["--from", src, "--to", str(tmp_path / "other"), "--move-scale", "0"])


def test_warmstart_switches_the_mdp_a_run_resumes_under(tmp_path):
    """deploy.warmstart --set env.…: the new run is recorded as trained under the source's switches updated by
    the new ones (evaluation uses them), its weights are the source's, and a resume accepts only those switches;
    a bad switch is refused and writes nothing."""
    import torch

    from common import checkpoint as ckpt
    from common.config import RunConfig, TrainConfig, checkpoint_env
    from deploy import warmstart
    from learner.ppo import resume_conflict

    src = os.path.join(SHIPPED, "dynamic", "E1_tfm", "checkpoint.pt")
    run = tmp_path / "run"
    assert warmstart.main(["--from", src, "--to", str(run), "--set", "env.robot.box_count=5"]) == 0
    before, after = ckpt.load(src), ckpt.load(str(run / "checkpoint.pt"))
    model = {"robot.leg_mass": 0.0, "robot.outer_pyramid": True, "robot.friction_margin": 0.0, "swing_path": False}
    assert checkpoint_env(before) == {"robot.box_count": 3, **model}
    assert checkpoint_env(after) == {"robot.box_count": 5, **model}
    assert all(torch.equal(before["actor"][k], v) for k, v in after["actor"].items())
    assert ev.mdp_switches(str(run / "checkpoint.pt")) == {"robot.box_count": 5, **model}
    pinned = tuple(f"env.{k}={v}" for k, v in model.items())
    for boxes, ok in ((5, True), (3, False)):
        rc = RunConfig(train=TrainConfig(), overrides=(f"env.robot.box_count={boxes}",) + pinned)
        assert (resume_conflict(rc, str(run / "checkpoint.pt")) is None) == ok
    with pytest.raises(SystemExit):
        warmstart.main(["--from", src, "--to", str(tmp_path / "bad"), "--set", "env.robot.no_such=1"])
    assert not (tmp_path / "bad").exists()


def test_policy_alone_runs_the_same_episodes_with_the_repairs_off(checkpoint):
    """--policy-alone: aggregate.policy_alone is the same episodes under REPAIRS_OFF (nothing repaired there)."""
    kw = dict(episodes=4, seed=7, feasibility="kinematic", workers=1, max_steps=40, progress=False)
    both = ev.evaluate(checkpoint, "E2", 300, policy_alone=True, **kw)["aggregate"]
    alone = ev.evaluate(checkpoint, "E2", 300, switches=dict(ev.REPAIRS_OFF), **kw)["aggregate"]
    assert both["policy_alone"] == {k: alone[k] for k in ev.ALONE_KEYS}
    assert alone["repaired"] == 0.0 and alone["relanded"] == 0.0 and both["repaired"] > 0.0

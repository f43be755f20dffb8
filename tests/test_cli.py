"""One RunConfig, every entry point's run flags generated from it (common/cli.py)."""

import dataclasses
import subprocess
import sys

import pytest

from common.cli import add_run_arguments, parser, run_config
from common.config import RunConfig


def _parse(argv, **kw):
    p = parser("prog", "doc")
    add_run_arguments(p, train=("env", "total_steps", "certificate", "max_policy_lag"), bus=("run", "worker_queue"),
                      actor=("envs",), flags={"worker_queue": "--queue"}, **kw)
    return run_config(p.parse_args(argv))


def test_flags_set_fields_and_the_file_fills_the_rest(tmp_path):
    base = RunConfig()
    base = dataclasses.replace(base, train=dataclasses.replace(base.train, env="E3", total_steps=77, seed=5),
                               bus=dataclasses.replace(base.bus, run="r1", dispatch_batch=4),
                               overrides=("ppo.gamma=0.9",))
    path = tmp_path / "run.json"
    base.save(str(path))
    rc = _parse(["--run-config", str(path), "--total-steps", "5", "--piles", "400,600", "--no-certificate",
                 "--queue", "3", "--set", "policy.gat_heads=2", "--epochs", "2"])
    assert (rc.train.env, rc.train.total_steps, rc.train.seed) == ("E3", 5, 5)  # file, flag, file
    assert (rc.train.n_piles, rc.train.piles_draw, rc.train.certificate) == (600, (400, 600), False)
    assert (rc.bus.run, rc.bus.dispatch_batch, rc.bus.worker_queue) == ("r1", 4, 3)
    assert rc.overrides == ("ppo.gamma=0.9", "policy.gat_heads=2", "ppo.ppo_epochs=2")
    assert rc.ppo().gamma == 0.9 and rc.ppo().ppo_epochs == 2 and rc.policy().gat_heads == 2
    env = rc.env()
    assert (env.kind, env.n_piles, env.piles_draw, env.tfm.certificate) == ("E3", 600, (400, 600), False)
    assert RunConfig.load(str(path)) == base  # the file round-trips


def test_without_a_file_the_flags_build_on_the_defaults():
    rc = _parse(["--env", "E2"])
    assert rc == dataclasses.replace(RunConfig(), train=dataclasses.replace(RunConfig().train, env="E2"))


def test_help_is_the_field_docstring_and_bad_values_are_refused(capsys):
    with pytest.raises(SystemExit):
        _parse(["--help"])
    out = " ".join(capsys.readouterr().out.split())
    assert "--max-policy-lag" in out and "drops frames acted with weights older" in out
    assert "--queue" in out and "(default 16)" in out
    with pytest.raises(SystemExit):
        _parse(["--env", "E9"])
    with pytest.raises(SystemExit):
        _parse(["--total-steps", "many"])


def test_a_missing_or_broken_run_config_is_a_clear_error(tmp_path):
    with pytest.raises(SystemExit, match="run config .*nope.json"):
        _parse(["--run-config", str(tmp_path / "nope.json")])
    bad = tmp_path / "bad.json"
    bad.write_text('{"train": {"no_such_field": 1}}')
    with pytest.raises(SystemExit, match="no_such_field"):
        _parse(["--run-config", str(bad)])


@pytest.mark.parametrize("module, flags", [
    ("learner.learner", ("--run-config", "--endpoint", "--max-policy-lag", "--total-steps")),
    ("actors.actor", ("--run-config", "--endpoint", "--actor-certificate", "--frames-ahead")),
    ("feasibility_workers.worker", ("--run-config", "--endpoint", "--queue", "--certificate")),
    ("deploy.local", ("--max-policy-lag", "--envs-per-actor", "--piles", "--certificate")),
    ("deploy.serial", ("--num-envs", "--piles", "--certificate")),
])
def test_every_entry_point_has_generated_help(module, flags):
    out = subprocess.run([sys.executable, "-m", module, "--help"], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert all(f in out.stdout for f in flags), [f for f in flags if f not in out.stdout]


def test_env_switches_reach_the_environment_and_bad_ones_are_refused():
    """`--set env.FIELD=VALUE` sets an MDP switch of the run's environment (typed like the field); a field the
    run's own flags own, an unknown one or a badly typed value stops the command line with its reason."""
    rc = _parse(["--env", "E2", "--set", "env.stall_escape=false", "env.cramped_landing=0.25",
                 "ppo.gamma=0.9", "env.robot.box_count=3"])
    env = rc.env()
    assert (env.kind, env.stall_escape, env.cramped_landing) == ("E2", False, 0.25)
    assert env.robot.box_count == 3 and env.robot.friction == 0.5  # one robot field set, the regime's others kept
    assert rc.env_switches() == {"stall_escape": False, "cramped_landing": 0.25, "robot.box_count": 3}
    for bad, why in (("env.kind=E3", "set by the run's own options"), ("env.no_such=1", "no such field"),
                     ("env.cramped_landing=far", "not a float"), ("gamma=0.9", "expected policy.FIELD"),
                     ("env.robot.hip_yaw=0", "not a scalar")):
        with pytest.raises(SystemExit, match=why):
            _parse(["--set", bad])


def test_terrain_switches_reach_the_fields_and_bad_ones_are_refused():
    """`--set env.terrain.FIELD=V` sets any TerrainConfig field of the run's fields (kept in the checkpoint like
    the other switches); values no field can be made of are refused with the reason."""
    from common.terrain import make_terrain

    rc = _parse(["--env", "E3", "--set", "env.terrain.field_size=2.4", "env.terrain.stair_height=0.035",
                 "env.terrain.stair_width=0.1"])
    env = rc.env()
    assert (env.terrain.field_size, env.terrain.stair_height, env.terrain.stair_width) == (2.4, 0.035, 0.1)
    assert rc.env_switches()["terrain.field_size"] == 2.4
    field = make_terrain("E3", 2400, 0, env.terrain)
    assert field.bounds == (0.0, 2.4, 0.0, 2.4) and field.piles[:, 2].max() == pytest.approx(0.035 * 23)
    for bad, why in (("env.terrain.field_size=-1", "field_size"), ("env.terrain.pile_radius=0.02", "overlap"),
                     ("env.terrain.height_range=nan", "height_range"), ("env.terrain.stairs=3", "no such field"),
                     ("env.terrain.min_spacing=wide", "not a float")):
        with pytest.raises(SystemExit, match=why):
            _parse(["--set", bad])


def test_training_presets():
    """deploy.local / deploy.serial default to the shipped recipe; --preset paper is the literal reading; flags
    given on the command line win over the preset."""
    from deploy.local import parse_args

    shipped = parse_args(["--logdir", "/tmp/x"]).rc
    assert shipped.train.preset == "shipped" and shipped.train.piles == (400, 500, 600)
    env, ppo = shipped.env(), shipped.ppo()
    assert (env.robot.box_count, ppo.ppo_epochs, ppo.minibatch_by) == (3, 5, "rows")
    assert env.reach_projection and env.stall_escape
    paper = parse_args(["--logdir", "/tmp/x", "--preset", "paper"]).rc
    env, ppo = paper.env(), paper.ppo()
    assert paper.train.piles == (600,) and env.robot.box_count == 1 and ppo.ppo_epochs == 10
    assert not (env.reach_projection or env.stall_escape or env.stance_projection) and env.selector_mapping == "all"
    mine = parse_args(["--logdir", "/tmp/x", "--piles", "500", "--epochs", "2", "--set", "env.robot.box_count=2"]).rc
    assert mine.train.piles == (500,) and mine.ppo().ppo_epochs == 2 and mine.env().robot.box_count == 2
    with pytest.raises(SystemExit):
        parse_args(["--preset", "fastest"])

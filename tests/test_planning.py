"""Planning on a user's field (deploy.planning, deploy.plan): a checked plan on a hand-written field, the policy
chosen by the heights, invalid input refused with its status, an unreachable target answered within budget."""

import json
import subprocess
import sys
import time

import numpy as np
import pytest

from common.field import make_field, read_field
from common.plan import check_plan, load_plan
from deploy.planning import Planner, terrain_class


def hex_course(x_max=0.9, y_max=0.6, pitch=0.05, step_at=None, rise=0.02, gap=None):
    """Pile tops on a hexagonal grid written out here (not common.terrain): optional steps up every `step_at`
    metres along x, optional gap (x_lo, x_hi) with no piles."""
    rows, dy = [], pitch * np.sqrt(3) / 2
    for r, y in enumerate(np.arange(0.02, y_max, dy)):
        for x in np.arange(0.02 + (pitch / 2) * (r % 2), x_max, pitch):
            if gap and gap[0] < x < gap[1]:
                continue
            z = rise * np.floor(x / step_at) if step_at else 0.0
            rows.append((round(x, 4), round(y, 4), z))
    return rows


def write_csv(path, rows):
    path.write_text("x,y,z\n" + "".join(f"{x},{y},{z}\n" for x, y, z in rows))
    return str(path)


@pytest.fixture(scope="module")
def planner():
    import torch

    torch.set_num_threads(1)
    return Planner()


def test_terrain_class_by_heights():
    assert terrain_class(make_field(hex_course(), None))[0] == "E1"
    assert terrain_class(make_field(hex_course(step_at=0.3), None))[0] == "E3"
    rng = np.random.default_rng(0)
    rows = [(x, y, rng.uniform(-0.03, 0.03)) for x, y, _ in hex_course()]
    kind, why = terrain_class(make_field(rows, None))
    assert kind == "E2" and "uneven" in why


def test_plan_on_a_written_field_is_ok_and_checked(planner, tmp_path):
    field = read_field(write_csv(tmp_path / "course.csv", hex_course()))
    result = planner.plan(field, (0.25, 0.3), (0.65, 0.3), budget_s=20)
    assert result.status == "ok", result.reason
    plan = json.loads(json.dumps(result.plan))  # as a reader gets it
    report = check_plan(load_plan(plan))
    assert report["ok"], report["failures"]
    assert plan["success"] and plan["steps"] and plan["status"] == "ok"
    piles = field.piles
    for step in plan["steps"]:  # every foothold is one of the file's piles, by its index
        feet = np.asarray(step["feet"])
        for leg in step["swing_legs"]:
            j = step["swing_piles"][step["swing_legs"].index(leg)]
            np.testing.assert_allclose(feet[leg - 1], piles[j])
        d = np.min(np.linalg.norm(feet[:, None, :] - piles[None], axis=2), axis=1)
        assert d.max() < 1e-9
    final = np.asarray(plan["steps"][-1]["com"][:2])
    assert np.linalg.norm(final - (0.65, 0.3)) <= 0.1
    assert plan["planning"]["policy"]["terrain_class"] == "E1"


def test_unreachable_target_is_partial_or_no_solution_within_budget(planner):
    field = make_field(hex_course(x_max=1.3, gap=(0.45, 0.95)), None)  # a 0.5 m gap: no stance over it
    t0 = time.monotonic()
    result = planner.plan(field, (0.2, 0.3), (1.15, 0.3), budget_s=5.0)
    elapsed = time.monotonic() - t0
    assert result.status in ("partial", "no_solution"), result.reason
    assert elapsed < 5.0 + 2.0, f"took {elapsed:.1f} s on a 5 s budget"
    assert result.summary["rollouts"] > 1, "the search ran within the budget"
    assert check_plan(load_plan(json.loads(json.dumps(result.plan))))["ok"]
    final = result.plan["steps"][-1]["com"] if result.plan["steps"] else result.plan["start"]["com"]
    assert final[0] < 0.45 + 0.15, "it cannot have crossed the gap"


@pytest.mark.parametrize("start, target, status", [
    ((5.0, 0.3), (0.6, 0.3), "invalid_start"),        # outside the bounds
    ((0.6, 0.3), (0.6, 9.0), "invalid_target"),       # outside the bounds
    ((0.3, 0.3), (0.32, 0.3), "invalid_target"),      # already inside the target area
    ((0.7, 0.3), (0.2, 0.3), "invalid_start"),        # in the gap: no stance reachable there
])
def test_invalid_start_and_target(planner, start, target, status):
    field = make_field(hex_course(x_max=1.3, gap=(0.55, 0.95)), None)
    result = planner.plan(field, start, target, budget_s=2.0)
    assert result.status == status and result.plan is None and result.reason


def run_cli(*args, timeout=300):
    p = subprocess.run([sys.executable, "-m", "deploy.plan", *args], capture_output=True, text=True, timeout=timeout)
    return p.returncode, json.loads(p.stdout.strip().splitlines()[-1]), p.stderr


def test_cli_writes_a_plan_and_a_picture(tmp_path):
    field = write_csv(tmp_path / "steps.csv", hex_course(step_at=0.3))
    out, png = tmp_path / "plan.json", tmp_path / "plan.png"
    code, summary, err = run_cli("--field", field, "--start", "0.2,0.3", "--target", "0.6,0.3,0.1", "--out",
                                 str(out), "--png", str(png))
    assert code == 0, err
    assert summary["status"] == "ok" and summary["steps"] > 0 and summary["final_dist_mm"] <= 100
    assert summary["policy_class"] == "E3" and "stairs" in summary["policy_why"]
    assert {"planning_s", "steps", "status", "final_dist_mm"} <= set(summary)
    plan = json.loads(out.read_text())
    assert plan["status"] == "ok" and check_plan(load_plan(plan))["ok"]
    assert png.stat().st_size > 10_000


@pytest.mark.parametrize("args, status", [
    (["--start", "0.2", "--target", "0.6,0.3"], "invalid_start"),
    (["--start", "0.2,0.3", "--target", "a,b"], "invalid_target"),
])
def test_cli_bad_input_exits_2(tmp_path, args, status):
    field = write_csv(tmp_path / "f.csv", hex_course())
    code, summary, _ = run_cli("--field", field, *args, "--out", str(tmp_path / "p.json"))
    assert code == 2 and summary["status"] == status
    assert not (tmp_path / "p.json").exists()


def test_cli_bad_field_exits_2(tmp_path):
    bad = tmp_path / "bad.csv"
    bad.write_text("x,y,z\n0.1,0.1,0\n0.1,0.1,0\n")
    code, summary, _ = run_cli("--field", str(bad), "--start", "0.1,0.1", "--target", "0.5,0.5")
    assert code == 2 and summary["status"] == "invalid_field" and "piles" in summary["reason"]


def test_start_where_the_legs_share_piles_is_invalid_start(planner):
    line = [(0.1 + 0.05 * i, 0.3, 0.0) for i in range(12)]  # piles on one line: no stance plane
    result = planner.plan(make_field(line, [0.0, 0.8, 0.0, 0.6]), (0.35, 0.3), (0.6, 0.3), budget_s=2.0)
    assert result.status == "invalid_start" and result.plan is None
    far = planner.plan(make_field(hex_course(), [-2.0, 2.0, -2.0, 2.0]), (1.8, 1.8), (0.3, 0.3), budget_s=2.0)
    assert far.status == "invalid_start"


def test_a_field_far_from_the_origin_plans_as_well(planner):
    shifted = [(x + 7.5, y - 4.0, z + 0.3) for x, y, z in hex_course()]  # a course in another frame
    result = planner.plan(make_field(shifted, None), (7.75, -3.7), (8.15, -3.7), budget_s=20)
    assert result.status == "ok", result.reason
    assert check_plan(load_plan(json.loads(json.dumps(result.plan))))["ok"]

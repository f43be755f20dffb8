"""The planner's friction model (common.robot.pyramid_friction): every stage that says "feasible" plans inside
the Coulomb cone of (1 − m) μ, so a transition that needs the outer pyramid's corners (|f_t| between μ f_n and
√2 μ f_n, what the paper's linearised cone |f_x|, |f_y| ≤ μ f_z admits) is refused by every stage, and one inside
the cone with its margin is certified with forces the cone holds."""

from __future__ import annotations

import copy
import dataclasses
import math

import numpy as np
import pytest
from conftest import UNCAPPED

from common.config import TFMConfig, regime_robot
from common.robot import Hexapod, pyramid_friction
from common.transition import Stage
from feasibility_workers.refutation import friction_reach
from feasibility_workers.tfm import TFM
from tests.test_tfm import COM, make_request

DYNAMIC = regime_robot("dynamic")
MU = DYNAMIC.friction


@pytest.fixture(scope="module")
def tfms() -> dict[str, TFM]:
    """The fast mode (every stage), the NLP alone (no refutation, certificate or hop bound) and the reference."""
    return {
        "fast": TFM(DYNAMIC, TFMConfig(**UNCAPPED)),
        "nlp": TFM(DYNAMIC, TFMConfig(certificate=False, refutation=False, hop_bound=False, **UNCAPPED)),
        "reference": TFM(DYNAMIC, mode="reference"),
    }


def diagonal_move(fraction_of_outer: float):
    """A diagonal CoM move whose x and y parts are each `fraction_of_outer` of the friction bound of the paper's
    outer pyramid at μ: near 1 it needs |f_x| ≈ |f_y| ≈ μ f_z, i.e. |f_t| ≈ √2 μ f_n."""
    cfg = TFMConfig()
    outer = friction_reach(DYNAMIC.step_duration, MU, cfg.n_intervals, DYNAMIC.gravity, cfg.check_tol)
    d = fraction_of_outer * outer
    return make_request(Hexapod(DYNAMIC), COM, COM + [d, d, 0.0], duration=DYNAMIC.step_duration)


def test_the_pyramid_is_inscribed_in_the_cone_with_the_margin():
    c = pyramid_friction(DYNAMIC)
    assert c == pytest.approx((1 - DYNAMIC.friction_margin) * MU / math.sqrt(2))
    assert math.sqrt(2) * c <= (1 - DYNAMIC.friction_margin) * MU + 1e-15  # the pyramid's corner is in the cone
    with pytest.raises(ValueError, match="friction_margin"):
        pyramid_friction(dataclasses.replace(DYNAMIC, friction_margin=1.0))


def test_a_move_on_the_outer_pyramids_corner_is_refused_by_every_stage(tfms):
    """0.8 of the outer bound on both axes: the paper's pyramid at μ holds it (the NLP with that pyramid finds
    forces with |f_t| / f_n > μ), the planner's model does not, whichever stage decides."""
    req = diagonal_move(0.8)
    outer = tfms["reference"].check(req, with_trajectory=True, mu=MU)
    assert outer.feasible, outer.message
    f = outer.trajectory["f"]
    loaded = f[..., 2] > 1e-3
    assert np.max(np.hypot(f[..., 0], f[..., 1])[loaded] / f[..., 2][loaded]) > MU  # it used the corners
    for name, tfm in tfms.items():
        res = tfm.check(req)
        assert not res.feasible, (name, res.message)
    assert tfms["fast"].check(req).stage is Stage.REFUTATION


def test_a_move_inside_the_cone_with_its_margin_is_certified_with_cone_forces(tfms):
    """Half the planner's bound along x and y: certified without a solve, the reference agrees, and every force
    of the witness lies inside the Coulomb cone of (1 − m) μ."""
    c = pyramid_friction(DYNAMIC)
    req = diagonal_move(0.5 * c / MU)
    res = tfms["fast"].check(req, with_trajectory=True)
    assert res.feasible and res.stage is Stage.CERTIFICATE, res.message
    assert tfms["reference"].check(req).feasible
    f = res.trajectory["f"]
    tol = TFMConfig().check_tol * DYNAMIC.mass * DYNAMIC.gravity
    assert np.all(np.hypot(f[..., 0], f[..., 1]) <= (1 - DYNAMIC.friction_margin) * MU * f[..., 2] + 2 * tol)


def test_check_plan_refuses_forces_on_the_outer_corners(dynamic_plan_for_friction):
    """A checked plan stays ok; the same plan with one force pushed to the outer pyramid's corner fails its
    friction row, although that force is inside the paper's pyramid at μ."""
    from common import plan as P

    plan = dynamic_plan_for_friction
    assert P.check_plan(plan)["ok"]
    bad = copy.deepcopy(plan)
    step = next(s for s in bad["steps"] if s["motion"]["checked"])
    f = step["motion"]["stance_forces"][0][0]
    f[0] = f[1] = 0.95 * MU * f[2]  # |f_t| = 1.34 μ f_n: within |f_x|, |f_y| ≤ μ f_z, outside the cone
    report = P.check_plan(bad)
    assert not report["ok"] and any("friction" in m for m in report["failures"]), report["failures"]


@pytest.fixture(scope="module")
def dynamic_plan_for_friction():
    """A TFM plan of the dynamic regime (test_plan's greedy E3 episode)."""
    from tests.test_plan import _plan

    return _plan("dynamic", steps=8)[1]

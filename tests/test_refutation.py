"""The refutation stage of the TFM (feasibility_workers/refutation.py): it says "infeasible" only where the NLP
cannot find a point, its bound is nearly reached by real NLP solutions, it never fires for the default robot, and
what it decides never reaches a solver (actors decide those steps themselves)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from conftest import UNCAPPED

from bench.requests import record_requests
from common.config import RobotConfig, TFMConfig, regime_robot
from common.robot import Hexapod, pyramid_friction
from common.transition import Reason, Stage
from feasibility_workers.refutation import friction_reach
from feasibility_workers.tfm import TFM
from tests.test_tfm import COM, make_request, no_solver

DYNAMIC = regime_robot("dynamic")


@pytest.fixture(scope="module")
def fast_dynamic() -> TFM:
    return TFM(DYNAMIC, TFMConfig(**UNCAPPED))


@pytest.fixture(scope="module")
def reference_dynamic() -> TFM:
    return TFM(DYNAMIC, mode="reference")


def reach(robot: RobotConfig) -> float:
    cfg = TFMConfig()
    return friction_reach(robot.step_duration, pyramid_friction(robot), cfg.n_intervals, robot.gravity, cfg.check_tol)


@pytest.fixture(scope="module")
def dynamic_requests():
    """MDP-proposed, endpoint-valid requests (E1–E3) at the dynamic regime's step duration."""
    return [dataclasses.replace(r, duration=DYNAMIC.step_duration) for r in record_requests(150, seed=5)]


def test_every_refuted_request_is_infeasible_for_the_reference_nlp(fast_dynamic, reference_dynamic,
                                                                   dynamic_requests):
    """Where friction binds (T = 0.12 s, μ = 0.15) the stage decides most of what the NLP rejects, and the tight
    reference NLP rejects every request it refutes; the requests it lets through get the reference's verdict,
    except where the fast NLP stops at its iteration cap (TFMConfig.max_iter) on a feasible one: the fast mode
    may be conservative, never optimistic (TFM's classification rule). One such request of these 150."""
    stages, rejected_by_nlp, capped = {}, 0, 0
    for req in dynamic_requests:
        res, ref = fast_dynamic.check(req), reference_dynamic.check(req)
        stages[res.stage] = stages.get(res.stage, 0) + 1
        if ref.feasible and not res.feasible and res.stage is Stage.NLP and "Maximum_Iterations" in res.message:
            capped += 1
            continue
        assert res.feasible == ref.feasible, (res.stage, res.message, ref.message)
        if res.stage is Stage.REFUTATION:
            assert res.reason is Reason.DYNAMICS and res.iterations == 0
            assert res.message.startswith(("friction bound", "box-limited hop")), res.message
        rejected_by_nlp += res.stage is Stage.NLP and not res.feasible
    refuted = stages.get(Stage.REFUTATION, 0)
    assert refuted >= 20 and refuted >= 4 * rejected_by_nlp, stages
    assert capped <= 2, capped


def test_the_bound_is_nearly_reached_and_never_passed(fast_dynamic, reference_dynamic):
    """Flat ground, stance feet at their box centres: moves of 98 % of the bound along x, y and the diagonal are
    feasible for the reference NLP (and not refuted); 2 % beyond it they are refuted and the reference agrees."""
    robot, r = Hexapod(DYNAMIC), reach(DYNAMIC)
    assert 0.006 < r < 0.0065  # 0.45 c g T² (c = 0.9 μ / √2, the inscribed pyramid) plus the tolerance's share
    for direction in ([1, 0, 0], [0, -1, 0], [1, 1, 0]):
        for scale, feasible in ((0.98, True), (1.02, False)):
            req = make_request(robot, COM, COM + scale * r * np.array(direction), duration=DYNAMIC.step_duration)
            res, ref = fast_dynamic.check(req), reference_dynamic.check(req)
            assert ref.feasible is feasible and res.feasible is feasible, (direction, scale, ref.message)
            assert (res.stage is Stage.REFUTATION) is (not feasible), res.message


def test_the_default_robot_is_never_refuted(fast):
    """At T = 0.5 s and μ = 0.5 the bound is a third of a metre, beyond any move the stance boxes allow."""
    assert reach(RobotConfig()) > 0.3
    stages = {fast.check(r).stage for r in record_requests(60, seed=6)}
    assert Stage.REFUTATION not in stages and Stage.CERTIFICATE in stages


def test_refuted_steps_are_decided_before_the_pool(fast_dynamic, monkeypatch):
    """`pre_decide` (what actors run before dispatching) refutes without the certificate or a solve, also with
    the actors' certificate off; a switched-off stage leaves the request to the NLP."""
    req = make_request(Hexapod(DYNAMIC), COM, COM + [0.015, 0.0, 0.0], duration=DYNAMIC.step_duration)
    no_solver(fast_dynamic, monkeypatch)
    monkeypatch.setattr(fast_dynamic, "witness", lambda *a, **k: pytest.fail("the certificate ran"))
    for certify in (True, False):
        res = fast_dynamic.pre_decide(req, certify=certify)
        assert (res.feasible, res.reason, res.stage) == (False, Reason.DYNAMICS, Stage.REFUTATION)
        assert res.solve_time > 0
    assert fast_dynamic.check(req).stage is Stage.REFUTATION
    off = TFM(DYNAMIC, TFMConfig(refutation=False, certificate=False, hop_bound=False))
    assert off.pre_decide(req) is None
    assert off.check(req).stage is Stage.NLP

"""Request sets for the feasibility benchmarks and tests: what actors send, a synthetic set, and a hard set.

- `record_requests`: proposals of the pile MDP on E1–E3 that pass the endpoint check, i.e. what actors send to
  the pool (nearly all of them are certified: see feasibility_workers/certificate.py).
- `make_requests`: synthetic transitions at rest on flat ground (feet at their box centres).
- `hard_requests`: recorded requests made hard for the certificate and the NLP alike: short step durations,
  CoM pushed towards the edge of the support triangle, large attitude changes; each still passes the endpoint
  check, so only the dynamics decide. `nlp_requests` keeps those the stages before the NLP cannot decide: the set
  the NLP pool is measured on.
"""

from __future__ import annotations

import numpy as np

from common.config import RobotConfig
from common.robot import TRIPODS, Hexapod
from common.transition import TransitionRequest


def make_requests(n: int, seed: int = 0, scale: float = 0.012, com=(0.6, 0.6, 0.075)) -> list[TransitionRequest]:
    """n transitions at rest: stance feet at their box centres at the start pose, swing targets at their box
    centres at the target pose, both on flat ground (z = 0); target CoM = start + U(±scale) in x, y and
    U(±scale/2) in z; tripods alternate. scale 0.012 → nearly all feasible (NLP solved); 0.025 → a mix with
    kinematic rejections."""
    hx, rng = Hexapod(), np.random.default_rng(seed)
    com0, eu = np.asarray(com, dtype=float), np.zeros(3)
    out = []
    for i in range(n):
        c = i % 2
        d = rng.uniform(-scale, scale, 3) * np.array([1.0, 1.0, 0.5])
        com1 = com0 + d
        stance = hx.box_center_world(TRIPODS[c], com0, eu)
        swing = hx.box_center_world(TRIPODS[1 - c], com1, eu)
        stance[:, 2] = swing[:, 2] = 0.0
        out.append(TransitionRequest(com0.copy(), eu.copy(), com1, eu.copy(), stance, swing, c,
                                     RobotConfig().step_duration))
    return out


def record_requests(n: int, seed: int = 0, kinds=("E1", "E2", "E3"), robot: RobotConfig | None = None
                    ) -> list[TransitionRequest]:
    """n transitions that the pile MDP proposes and that pass the endpoint (kinematic) check, i.e. what actors
    send to the pool, split over `kinds` (600 piles), for `robot` (default: RobotConfig(); its step duration is
    the requests'). The walk is bench.tfm's (seeded random actions: log-uniform motion amplitude ≥ 0.03,
    in-box footholds with probability 0.5); a step that passes is committed as feasible (in the default regime
    the NLP has rejected none such in training) so the requests come from states all along episodes."""
    from actors.mdp import PileMDP
    from bench.tfm import draw_action
    from common.config import EnvConfig
    from feasibility_workers.tfm import TFM

    out: list[TransitionRequest] = []
    for j, kind in enumerate(kinds):
        mdp = PileMDP(EnvConfig(kind=kind, n_piles=600, robot=robot or RobotConfig()))
        check = TFM(mdp.cfg.robot, mdp.cfg.tfm).kinematic_check
        rng = np.random.default_rng([seed, j])
        state = mdp.reset(int(rng.integers(2**31)))
        while len(out) < n * (j + 1) // len(kinds):
            prop = mdp.propose(state, draw_action(rng, mdp, state, 0.03, 0.5))
            res = check(prop.request) if prop.request is not None else None
            if res is not None and res.feasible:
                out.append(prop.request)
            step = mdp.commit(state, prop, res)
            state = step.state
            if step.terminated or step.truncated:
                state = mdp.reset(int(rng.integers(2**31)))
    return out


def nlp_requests(n: int, seed: int = 0, robot: RobotConfig | None = None) -> list[TransitionRequest]:
    """n requests that the actors' stages (`TFM.pre_decide`: refutation, the closed-form certificate profiles)
    cannot decide, i.e. what the worker pool gets: the path LPs, then the NLP. robot None: hard requests of the
    default robot (`hard_requests`: its MDP's own proposals nearly never need the pool); a robot (a regime's):
    its MDP's recorded proposals (`record_requests`) that those stages leave undecided."""
    from feasibility_workers.tfm import TFM

    tfm, out, k = TFM(robot), [], 0
    while len(out) < n:
        more = max(2 * (n - len(out)), 8)
        batch = (hard_requests(more, seed=seed + 1000 * k) if robot is None
                 else record_requests(4 * more, seed=seed + 1000 * k, robot=robot))
        out += [r for r in batch if tfm.pre_decide(r) is None]
        k += 1
    return out[:n]


def hard_requests(n: int, seed: int = 0) -> list[TransitionRequest]:
    """n endpoint-valid requests on which the certificate often fails, made from recorded MDP requests.

    Each takes one recorded request and applies, in turn: (1) both poses shifted horizontally by the same
    vector in a random direction, as far as the endpoint boxes allow (bisection), times U(0.5, 1): the CoM
    near or past the edge of the support triangle; (2) a roll/pitch change of up to ±0.3 rad added to the
    target attitude, halved until the boxes hold; (3) a duration log-uniform in [0.03, 0.3] s. Steps that break
    the endpoint check are undone, so every request reaches the certificate/NLP stages."""
    from feasibility_workers.tfm import endpoint_check

    robot = Hexapod()
    rng = np.random.default_rng([seed, 7])
    base = record_requests(n, seed=seed + 1)
    out = []
    for req in base:
        d = dict(req.__dict__)

        def valid(changes) -> bool:
            return endpoint_check(robot, TransitionRequest(**{**d, **changes})) is None

        direction = np.array([*rng.normal(size=2), 0.0])
        direction /= np.linalg.norm(direction)
        lo, hi = 0.0, 0.15
        for _ in range(10):
            mid = (lo + hi) / 2
            lo, hi = (mid, hi) if valid({"com0": req.com0 + mid * direction, "com1": req.com1 + mid * direction}) \
                else (lo, mid)
        shift = lo * rng.uniform(0.5, 1.0) * direction
        d["com0"], d["com1"] = req.com0 + shift, req.com1 + shift
        tilt = np.array([*rng.uniform(-0.3, 0.3, 2), 0.0])
        for _ in range(6):
            if valid({"euler1": req.euler1 + tilt}):
                d["euler1"] = req.euler1 + tilt
                break
            tilt = tilt / 2
        d["duration"] = float(np.exp(rng.uniform(np.log(0.03), np.log(0.3))))
        out.append(TransitionRequest(**d))
    return out

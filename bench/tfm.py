"""Cost and accuracy of the transition feasibility model on transitions the pile MDP actually proposes.

    python -m bench.tfm --n 300 --seed 0

Walks PileMDP episodes on E1, E2 and E3 (600 piles) with seeded random actions, times `TFM.check` (fast mode:
refutation and certificate first) on every proposed transition, re-decides each with the reference mode, and
commits the fast verdict so the walk moves on after feasible steps (states are not all initial). On the requests
that pass the endpoint check it also times, side by side in the same run, the certificate alone (`TFM.witness`)
and the NLP alone (the fast mode with refutation and certificate off). Prints a human summary and, on the last
line, one JSON object: `cert_share` and `refute_share` (shares of endpoint-passing requests the certificate and
the refutation decide; `hop_share`: the part of the latter the hop bound decides), `nlp_n` (how many the NLP
still had to solve), `refuted_of_nlp_rejections` (share of the NLP's rejections the refutation decided without
it), `cert_median_ms`, `check_median_ms` (the whole fast check),
`nlp_median_ms` (the NLP alone), `speedup` = nlp / check, `cert_nlp_disagree` (fast vs NLP alone: 0 when the
stages change no verdict), `false_feasible` and `agreement` against the reference mode. `--hard N` adds the same
figures on N requests of `bench.requests.hard_requests` (short steps, CoM at the box limits, large attitude
changes, μ cycled through the configured value, 0.2 and 0.1) under "hard". `--walk-mdp` picks whose proposals
are walked: a run's MDP without the TFM (default, what a kinematics-only planner proposes) or with it (in the
dynamic regime its repairs stay within the friction bound, EnvConfig.reach_within_friction).

Action distribution. Uniform actions in (−1, 1)⁸ almost never pass the endpoint boxes (a full-scale action moves
the CoM further than the stance boxes' radial half-size allows, and a uniform selector often picks a pile outside
the swing box), so they would time only the numpy pre-check. The bench therefore draws the motion
part (ΔCoM, Δroll, Δpitch) as a uniform direction times a log-uniform amplitude in [--min-amplitude, 1], and
with probability --select-in-box per swing leg picks a candidate pile that lies in the leg's box (as a trained
policy would), otherwise a uniform selector. Both are found through `PileMDP.propose` only.
"""

from __future__ import annotations

from common.threads import one_thread  # noqa: E402

one_thread()  # before numpy is imported: one core per solver process

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import json  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

from actors.mdp import PileMDP  # noqa: E402
from common.config import REGIMES, EnvConfig, RobotConfig, regime_robot  # noqa: E402
from common.config import TFMConfig  # noqa: E402
from common.transition import FeasibilityResult, Reason, Stage  # noqa: E402
from feasibility_workers.hop import PREFIX as HOP_PREFIX  # noqa: E402
from feasibility_workers.tfm import TFM  # noqa: E402

KINDS = ("E1", "E2", "E3")


def selector_value(k: int, n_candidates: int) -> float:
    """The action value that makes PileMDP.propose pick candidate k (the middle of k's interval)."""
    return -1.0 + (2.0 * k + 1.0) / n_candidates


def in_box_candidates(mdp: PileMDP, state, action: np.ndarray) -> list[list[int]]:
    """Per swing leg, the candidate indices whose pile lies inside the leg's box at the proposed pose."""
    n_c = mdp.cfg.n_candidates
    legs = state.swing_legs
    good: list[list[int]] = [[], [], []]
    for k in range(n_c):
        a = action.copy()
        a[5:] = selector_value(k, n_c)
        prop = mdp.propose(state, a)
        if prop.request is None:
            return good
        inside = mdp.robot.reachable(legs, prop.request.swing_feet, prop.com, prop.euler)
        for j in range(3):
            if inside[j]:
                good[j].append(k)
    return good


def draw_action(rng: np.random.Generator, mdp: PileMDP, state, min_amplitude: float, p_in_box: float) -> np.ndarray:
    direction = rng.uniform(-1.0, 1.0, 5)
    amplitude = float(np.exp(rng.uniform(np.log(min_amplitude), 0.0)))
    action = np.concatenate([amplitude * direction, rng.uniform(-1.0, 1.0, 3)])
    if p_in_box > 0:
        good = in_box_candidates(mdp, state, action)
        n_c = mdp.cfg.n_candidates
        for j in range(3):
            if good[j] and rng.random() < p_in_box:
                action[5 + j] = selector_value(int(rng.choice(good[j])), n_c)
    return action


RELAXED_MU = 10.0
"""Friction coefficient at which the cones no longer bind: an NLP rejection that this μ turns feasible is the
friction's; one that stays is the unilateral forces' and the stance boxes' along the horizon."""


def timed(fn, *args, **kwargs):
    t0 = time.perf_counter()
    out = fn(*args, **kwargs)
    return out, (time.perf_counter() - t0) * 1e3


def measure(req, fast: TFM, nlp_only: TFM, reference: TFM, mu=None) -> dict:
    """One request: the certificate-first check, and for endpoint-passing requests the certificate alone and the
    NLP alone; the reference verdict."""
    res, ms = timed(fast.check, req, mu=mu)
    row = {"ms": ms, "reason": res.reason, "stage": res.stage, "feasible": res.feasible,
           "iterations": res.iterations, "ref_feasible": reference.check(req, mu=mu).feasible,
           "duration": req.duration, "hop": res.stage is Stage.REFUTATION and res.message.startswith(HOP_PREFIX)}
    if res.stage in (Stage.REFUTATION, Stage.CERTIFICATE, Stage.NLP):
        row["cert_ms"] = timed(fast.witness, req, mu)[1]
        nlp, row["nlp_ms"] = timed(nlp_only.check, req, mu=mu)
        row["nlp_feasible"] = nlp.feasible
        if not nlp.feasible:  # what binds: the same NLP with the friction cones opened up (μ = RELAXED_MU)
            row["friction_bound"] = nlp_only.check(req, mu=RELAXED_MU).feasible
    return row


def walk(kind: str, n: int, seed: int, fast: TFM, nlp_only: TFM, reference: TFM, args) -> list[dict]:
    """n checked transitions on terrain `kind`; episodes restart on success, truncation or leaving the field."""
    mdp = PileMDP(EnvConfig(kind=kind, n_piles=600, robot=bench_robot(args), feasibility=args.walk_mdp))
    rng = np.random.default_rng([seed, KINDS.index(kind)])
    state = mdp.reset(int(rng.integers(2**31)))
    rows = []
    while len(rows) < n:
        action = draw_action(rng, mdp, state, args.min_amplitude, args.select_in_box)
        prop = mdp.propose(state, action)
        if prop.request is None:  # the CoM left the field: nothing to check
            state = mdp.reset(int(rng.integers(2**31)))
            continue
        row = measure(prop.request, fast, nlp_only, reference)
        rows.append({"kind": kind, "step": state.step, **row})
        res = FeasibilityResult(row["feasible"], row["reason"])
        step = mdp.commit(state, prop, res)
        state = step.state
        if step.terminated or step.truncated:
            state = mdp.reset(int(rng.integers(2**31)))
    return rows


def bench_robot(args) -> RobotConfig:
    """The robot of --regime, with --duration instead of its step duration when given."""
    robot = regime_robot(args.regime)
    return robot if args.duration is None else dataclasses.replace(robot, step_duration=args.duration)


def percentile(values, q) -> float:
    return float(np.percentile(values, q)) if len(values) else float("nan")


def summarise(rows: list[dict], build_s: float) -> dict:
    ms = np.array([r["ms"] for r in rows])
    valid = np.array(["nlp_ms" in r for r in rows])  # passed the endpoint check: refutation, certificate or NLP
    cert = np.array([r["stage"] is Stage.CERTIFICATE for r in rows])
    refuted = np.array([r["stage"] is Stage.REFUTATION for r in rows])
    nlp = valid & ~cert & ~refuted  # the NLP decided
    feas = np.array([r["feasible"] for r in rows])
    ref = np.array([r["ref_feasible"] for r in rows])
    nlp_ms = np.array([r.get("nlp_ms", np.nan) for r in rows])
    nlp_feas = np.array([r.get("nlp_feasible", False) for r in rows])
    cert_ms = np.array([r.get("cert_ms", np.nan) for r in rows])
    pre = ~valid
    check_median = percentile(ms[valid], 50)
    return {
        "n": len(rows),
        "median_ms": float(np.median(ms)),
        "p95_ms": percentile(ms, 95),
        "valid_n": int(valid.sum()),
        "cert_share": float(cert.sum() / max(valid.sum(), 1)),
        "refute_share": float(refuted.sum() / max(valid.sum(), 1)),
        "hop_share": float(sum(r["hop"] for r in rows) / max(valid.sum(), 1)),
        "cert_median_ms": percentile(cert_ms[valid], 50),
        "check_median_ms": check_median,
        "check_p95_ms": percentile(ms[valid], 95),
        "nlp_median_ms": percentile(nlp_ms[valid], 50),
        "nlp_p95_ms": percentile(nlp_ms[valid], 95),
        "speedup": percentile(nlp_ms[valid], 50) / check_median if valid.any() else float("nan"),
        "nlp_n": int(nlp.sum()),
        "nlp_share": float(nlp.sum() / max(valid.sum(), 1)),
        "nlp_decided_median_ms": percentile(ms[nlp], 50),
        "nlp_feasible_median_ms": percentile(nlp_ms[valid & nlp_feas], 50),
        "nlp_infeasible_median_ms": percentile(nlp_ms[valid & ~nlp_feas], 50),
        "pre_check_median_ms": percentile(ms[pre], 50),
        "pre_check_share": float(pre.mean()),
        "nlp_reject_share": float((valid & ~nlp_feas).sum() / max(valid.sum(), 1)),
        "refuted_of_nlp_rejections": float(refuted.sum() / max((valid & ~nlp_feas).sum(), 1)),
        "nlp_reject_friction": int(sum(r.get("friction_bound", False) for r in rows)),
        "nlp_reject_other": int(sum(r.get("friction_bound") is False for r in rows)),
        "cert_nlp_disagree": int(np.sum(valid & (feas != nlp_feas))),
        "time_limit": int(sum(r["reason"] is Reason.TIME_LIMIT for r in rows)),
        "feasible_share": float(feas.mean()),
        "agreement": float(np.mean(feas == ref)),
        "nlp_agreement": float(np.mean(feas[nlp] == ref[nlp])) if nlp.any() else float("nan"),
        "false_feasible": int(np.sum(feas & ~ref)),
        "false_infeasible": int(np.sum(~feas & ref)),
        "mean_state_step": float(np.mean([r["step"] for r in rows])),
        "build_s": build_s,
        "duration_s": float(rows[0]["duration"]) if rows else None,
    }


def print_human(rows: list[dict], s: dict, title: str) -> None:
    print(f"{title}: {s['n']} requests; reference mode re-decides each.")
    for kind in dict.fromkeys(r["kind"] for r in rows):
        counts: dict[str, int] = {}
        for r in rows:
            if r["kind"] == kind:
                counts[r["reason"].value] = counts.get(r["reason"].value, 0) + 1
        print(f"  {kind}: {sum(counts.values())} checks, reasons {dict(sorted(counts.items()))}")
    print(f"  all checks: median {s['median_ms']:.2f} ms, p95 {s['p95_ms']:.2f} ms")
    print(f"  endpoint check resolved {100 * s['pre_check_share']:.1f} % (median {s['pre_check_median_ms']:.3f} ms)")
    print(f"  {s['valid_n']} passed it: the refutation decided {100 * s['refute_share']:.1f} % "
          f"(the hop bound {100 * s['hop_share']:.1f} %) "
          f"({100 * s['refuted_of_nlp_rejections']:.0f} % of the NLP's rejections), the NLP {s['nlp_n']}, "
          f"the certificate {100 * s['cert_share']:.1f} % "
          f"(certificate alone {s['cert_median_ms']:.3f} ms median); whole check median {s['check_median_ms']:.2f} ms, "
          f"p95 {s['check_p95_ms']:.2f} ms")
    print(f"  the NLP alone on the same requests: median {s['nlp_median_ms']:.1f} ms, p95 {s['nlp_p95_ms']:.1f} ms "
          f"(feasible {s['nlp_feasible_median_ms']:.1f} ms, infeasible {s['nlp_infeasible_median_ms']:.1f} ms); "
          f"speedup {s['speedup']:.1f}x; it rejects {100 * s['nlp_reject_share']:.1f} % of them "
          f"({s['nlp_reject_friction']} feasible with the friction cones opened, {s['nlp_reject_other']} not), "
          f"{s['time_limit']} by time limit; the fast check vs NLP alone disagree on {s['cert_nlp_disagree']}")
    print(f"  vs reference: agreement {100 * s['agreement']:.1f} % (NLP-decided {100 * s['nlp_agreement']:.1f} %), "
          f"false feasible {s['false_feasible']}, false infeasible {s['false_infeasible']}")


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=300, help="transitions in total, split over E1, E2, E3")
    ap.add_argument("--seed", type=int, default=0, help="seed of the walks (default %(default)s)")
    ap.add_argument("--min-amplitude", type=float, default=0.03,
                    help="lower end of the log-uniform amplitude of the motion action dims (upper end 1)")
    ap.add_argument("--select-in-box", type=float, default=0.5,
                    help="probability per swing leg of choosing a candidate pile inside its box")
    ap.add_argument("--duration", type=float, default=None,
                    help="step duration T (s) proposed by the MDP; default RobotConfig.step_duration")
    ap.add_argument("--regime", default="default", choices=sorted(REGIMES),
                    help="the robot's regime (common.config.REGIMES): its step duration and friction decide both "
                         "the MDP's requests and the TFMs (default %(default)s)")
    ap.add_argument("--walk-mdp", default="kinematic", choices=["kinematic", "tfm"],
                    help="the MDP whose proposals are checked: that of a run without the TFM (default: what a "
                         "kinematics-only planner proposes) or with it; they differ only where the TFM's friction "
                         "bound caps the MDP's repairs (EnvConfig.reach_within_friction, the dynamic regime)")
    ap.add_argument("--hard", type=int, default=0,
                    help="also measure N requests of bench.requests.hard_requests (reported under \"hard\")")
    args = ap.parse_args(argv)
    robot = bench_robot(args)
    fast = TFM(robot, mode="fast")
    nlp_only = TFM(robot, TFMConfig(certificate=False, refutation=False, hop_bound=False))
    reference = TFM(robot, mode="reference")
    rows = []
    for i, kind in enumerate(KINDS):
        rows += walk(kind, args.n // len(KINDS) + (i < args.n % len(KINDS)), args.seed, fast, nlp_only, reference,
                     args)
    s = summarise(rows, fast.build_s)
    s["regime"], s["friction"], s["walk_mdp"] = args.regime, robot.friction, args.walk_mdp
    print_human(rows, s, f"TFM fast mode on MDP transitions (E1/E2/E3, 600 piles, regime {args.regime}: "
                         f"T = {s['duration_s']} s, mu = {robot.friction})")
    if args.hard:
        from bench.requests import hard_requests

        mus = (None, 0.2, 0.1)
        hard = [{"kind": "hard", "step": 0, **measure(r, fast, nlp_only, reference, mus[i % 3])}
                for i, r in enumerate(hard_requests(args.hard, seed=args.seed))]
        s["hard"] = summarise(hard, fast.build_s)
        print_human(hard, s["hard"], "hard set (bench.requests.hard_requests, T in [0.03, 0.3] s, mu cycled)")
    print(f"  build {s['build_s']:.2f} s (certificate included); mean episode step of the checked states "
          f"{s['mean_state_step']:.1f}")
    print(json.dumps(_finite(s)))
    return s


def _finite(d: dict) -> dict:
    return {k: _finite(v) if isinstance(v, dict) else (None if isinstance(v, float) and not np.isfinite(v) else v)
            for k, v in d.items()}


if __name__ == "__main__":
    main()

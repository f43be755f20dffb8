"""Env steps/s: the MDP's own cost (feasibility stubbed out of the timing) vs with the in-process TFM.

    python -m bench.env [--steps 2000] [--env E1] [--piles 600] [--field-size 1.2] [--boxes 3]

The stub replays the verdicts the real checker gave on the same seeded trajectory, so both runs walk the same
states (the TorchRL env is seeded like the core, so it walks them too). Timed per step: propose + commit + observe (the MDP core), and the TorchRL
`PileEnv.step` wrapper around it. Last line: one JSON object.
"""

from __future__ import annotations

from common.threads import one_thread  # noqa: E402

one_thread(force=False)

import argparse  # noqa: E402
import json  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402


def _actions(n: int, seed: int) -> np.ndarray:
    """Random actions biased to nearby footholds, so a fair share of steps is accepted and the state moves."""
    a = np.random.default_rng(seed).uniform(-1, 1, (n, 8)).astype(np.float32)
    a[:, :5] *= 0.4
    a[:, 5:] = np.minimum(a[:, 5:], -0.5)
    return a


def run_core(mdp, actions, checker, seed: int):
    """Step the MDP core; returns per-step wall times (s) of the whole step and of the checker alone."""
    state = mdp.reset(seed)
    total, check, verdicts = [], [], []
    for i, a in enumerate(actions):
        t0 = time.perf_counter()
        prop = mdp.propose(state, a)
        t1 = time.perf_counter()
        res = None if prop.request is None else checker(prop.request)
        t2 = time.perf_counter()
        step = mdp.commit(state, prop, res)
        mdp.observe(step.state)
        t3 = time.perf_counter()
        total.append(t3 - t0)
        check.append(t2 - t1)
        verdicts.append(res)
        state = mdp.reset(seed + i + 1) if step.terminated or step.truncated else step.state
    return np.array(total), np.array(check), verdicts


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=2000, help="env steps timed (default %(default)s)")
    ap.add_argument("--env", default="E1", help="terrain (default %(default)s)")
    ap.add_argument("--piles", type=int, default=600, help="Np (default %(default)s)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the episodes and actions (default %(default)s)")
    ap.add_argument("--field-size", type=float, default=1.2, help="field side, m (default %(default)s; 2.4 with "
                    "--piles 2400 keeps the training density)")
    ap.add_argument("--boxes", type=int, default=3, help="kinematic boxes per leg (default %(default)s, the shipped "
                    "recipe's)")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)

    from actors.env import PileEnv, make_checker
    from actors.mdp import PileMDP
    import dataclasses

    from common.config import EnvConfig, TerrainConfig, env_piles

    cfg = EnvConfig(kind=args.env, feasibility="tfm", terrain=TerrainConfig(field_size=args.field_size),
                    **env_piles(args.piles))
    cfg = dataclasses.replace(cfg, robot=dataclasses.replace(cfg.robot, box_count=args.boxes))
    mdp = PileMDP(cfg)
    tfm = make_checker(cfg)
    actions = _actions(args.steps, args.seed)

    # Pass 1, real TFM: times the step with the check in process and records each verdict for the stub.
    recorded: dict = {}
    tot_tfm, chk_tfm, verdicts = run_core(mdp, actions, Recorder(tfm, recorded), args.seed)
    # Pass 2, same seed and actions, verdicts replayed: the MDP's own cost is the step minus the lookup.
    stub = lambda r: recorded[_key(r)]  # noqa: E731
    tot_stub, chk_stub, _ = run_core(mdp, actions, stub, args.seed)
    core = tot_stub - chk_stub

    # The TorchRL wrapper draws its own episode seeds: time its step minus the (real) check inside it.
    timed = Recorder(tfm, {})
    env = PileEnv(cfg, seed=args.seed, checker=timed)
    td = env.reset()
    env_times = []
    for a in actions:
        td["action"] = torch.from_numpy(a)
        before = timed.seconds
        t0 = time.perf_counter()
        td = env.step(td)
        env_times.append(time.perf_counter() - t0 - (timed.seconds - before))
        td = env.reset() if td["next", "done"].item() else env.step_mdp(td)
    env_times = np.array(env_times)

    accepted = np.mean([v is not None and v.feasible for v in verdicts])
    out = {
        "env": args.env,
        "piles": args.piles,
        "field_size": args.field_size,
        "boxes": args.boxes,
        "steps": args.steps,
        "accepted_share": round(float(accepted), 3),
        "mdp_core_median_ms": round(float(np.median(core)) * 1e3, 4),
        "mdp_core_p95_ms": round(float(np.percentile(core, 95)) * 1e3, 4),
        "mdp_core_steps_s": round(1.0 / float(np.mean(core)), 1),
        "torchrl_step_excl_check_median_ms": round(float(np.median(env_times)) * 1e3, 4),
        "with_tfm_steps_s": round(len(tot_tfm) / float(np.sum(tot_tfm)), 1),
        "with_tfm_check_share": round(float(np.sum(chk_tfm) / np.sum(tot_tfm)), 3),
        "target_core_ms": 0.5,
    }
    print(f"MDP core: median {out['mdp_core_median_ms']:.3f} ms/step ({out['mdp_core_steps_s']:.0f} steps/s); "
          f"TorchRL wrapper step: {out['torchrl_step_excl_check_median_ms']:.3f} ms; with the in-process TFM: "
          f"{out['with_tfm_steps_s']:.0f} steps/s, {100 * out['with_tfm_check_share']:.0f}% of the time in the check")
    print(json.dumps(out))
    return 0


def _key(request) -> bytes:
    return b"".join(np.ascontiguousarray(v).tobytes() for v in request.as_dict().values() if isinstance(v, np.ndarray))


class Recorder:
    """A checker that calls the real TFM, remembers each verdict by request and adds up the time spent."""

    def __init__(self, tfm, store: dict):
        self.tfm, self.store, self.seconds = tfm, store, 0.0

    def __call__(self, request):
        t0 = time.perf_counter()
        self.store[_key(request)] = res = self.tfm(request)
        self.seconds += time.perf_counter() - t0
        return res


if __name__ == "__main__":
    raise SystemExit(main())

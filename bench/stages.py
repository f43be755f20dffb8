"""Where a policy's proposals are decided, and what each TFM stage costs per env step (issue 29).

    python -m bench.stages --regime dynamic --env E1 --steps 3000

Steps --envs pile MDPs with a fresh policy (the `bench.pipeline` initial policy: --set overrides, default
policy.init_selector_loc=-1.2 policy.init_log_std=-1.6), as an actor does: every proposal first goes through the
actor's stages (`TFM.pre_decide`: endpoint check, refutation, the closed-form certificate profiles); what they
leave is decided by the workers' `TFM.check` in process, as a worker decides a request an actor marked
`closed_form_tried` (the path profiles, the hop bound, the NLP), and timed (process CPU time). Prints, per deciding
stage (a certificate by its profile, the hop bound apart from the refutation, the NLP split by verdict), the
share of env steps, the median CPU per request and the share of the pool's CPU; the last line is JSON with
`pool_cpu_ms_per_step`, `pool_share` (steps that reach the pool) and `nlp_share` (steps the NLP decides). The
times of a pool row include the profiles tried before it (a torque witness costs the failed path and tilt LPs).
"""

from __future__ import annotations

from common.threads import one_thread  # noqa: E402

one_thread()

import argparse  # noqa: E402
import json  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

from feasibility_workers.certificate import PATH_PROFILES  # noqa: E402
from feasibility_workers.hop import PREFIX as HOP_PREFIX  # noqa: E402


def stage_of(tfm, request, result) -> str:
    """The row a pool result counts under."""
    stage = result.stage.value
    if stage == "certificate":
        return tfm.witness(request).profile
    if stage == "refutation" and result.message.startswith(HOP_PREFIX):
        return "hop"
    if stage == "nlp":
        return "nlp_feasible" if result.feasible else "nlp_infeasible"
    return stage


def main(argv=None) -> dict:
    import torch
    from tensordict import TensorDict

    from actors.mdp import PileMDP
    from bench.pipeline import POLICY_SET
    from common.config import EnvConfig, PolicyConfig, parse_overrides, regime_robot
    from common.policy import OBS_KEYS, make_actor
    from feasibility_workers.tfm import TFM

    p = argparse.ArgumentParser(prog="python -m bench.stages", description=__doc__.split("\n\n")[0])
    p.add_argument("--regime", default="dynamic", help="robot regime (default %(default)s)")
    p.add_argument("--env", default="E1", help="terrain (default %(default)s)")
    p.add_argument("--piles", type=int, default=600, help="piles per field (default %(default)s)")
    p.add_argument("--steps", type=int, default=3000, help="env steps (default %(default)s)")
    p.add_argument("--envs", type=int, default=8, help="environments stepped together (default %(default)s)")
    p.add_argument("--seed", type=int, default=0, help="seed of the fields and the policy (default %(default)s)")
    p.add_argument("--set", nargs="*", default=POLICY_SET, metavar="policy.FIELD=VALUE",
                   help="initial policy overrides (default %(default)s)")
    a = p.parse_args(argv)
    torch.manual_seed(a.seed)
    policy = make_actor(PolicyConfig(**parse_overrides(a.set)["policy"]))
    mdp = PileMDP(EnvConfig(kind=a.env, n_piles=a.piles, robot=regime_robot(a.regime), feasibility="tfm"))
    tfm = TFM(mdp.cfg.robot, mdp.cfg.tfm)
    rng = np.random.default_rng(a.seed)
    states = [mdp.reset(int(rng.integers(2**31))) for _ in range(a.envs)]
    cpu: dict[str, list[float]] = {}
    steps, t0 = 0, time.perf_counter()
    while steps < a.steps:
        obs = [mdp.observe(s) for s in states]
        batch = {k: torch.from_numpy(np.stack([o[k] for o in obs])) for k in OBS_KEYS}
        with torch.inference_mode():
            actions = policy(TensorDict(batch, batch_size=[a.envs]))["action"].numpy()
        for i, state in enumerate(states):
            prop = mdp.propose(state, actions[i])
            result = None if prop.request is None else tfm.pre_decide(prop.request)
            if prop.request is None:  # the CoM left the field: nothing to check
                cpu.setdefault("actor: no request", []).append(0.0)
            elif result is not None:
                cpu.setdefault("actor: " + result.stage.value, []).append(0.0)
            else:
                c0 = time.process_time()
                result = tfm.check(prop.request, profiles=PATH_PROFILES)
                cpu.setdefault(stage_of(tfm, prop.request, result), []).append(time.process_time() - c0)
            step = mdp.commit(state, prop, result)
            states[i] = mdp.reset(int(rng.integers(2**31))) if step.terminated or step.truncated else step.state
            steps += 1
        if steps % (25 * a.envs) < a.envs:
            print(f"[stages] {steps}/{a.steps} steps, {steps / (time.perf_counter() - t0):.0f} steps/s", flush=True)
    pool = {k: v for k, v in cpu.items() if not k.startswith("actor")}
    pool_total = sum(sum(v) for v in pool.values())
    rows = {k: {"share_of_steps": len(v) / steps, "median_ms": 1e3 * float(np.median(v)),
                "share_of_pool_cpu": sum(v) / max(pool_total, 1e-12) if k in pool else 0.0}
            for k, v in sorted(cpu.items())}
    for k, r in rows.items():
        print(f"  {k:22s} {100 * r['share_of_steps']:5.1f} % of steps, median {r['median_ms']:6.1f} ms, "
              f"{100 * r['share_of_pool_cpu']:4.0f} % of the pool's CPU")
    out = {"regime": a.regime, "env": a.env, "piles": a.piles, "steps": steps, "stages": rows,
           "pool_cpu_ms_per_step": 1e3 * pool_total / steps,
           "pool_share": sum(len(v) for v in pool.values()) / steps,
           "nlp_share": sum(len(v) for k, v in pool.items() if k.startswith("nlp")) / steps}
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()

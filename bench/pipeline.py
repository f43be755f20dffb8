"""The whole training pipeline, measured in one run (`python -m bench.pipeline`, ~15 min with the defaults).

1. The feasibility pool alone (bench.pool's replay, from the router's own session with no learner competing, of
   the requests that still need the NLP: `bench.requests.nlp_requests`): pool_w1_req_s, pool_w2_req_s, each the
   median of --pool-rounds rounds that alternate 1 and 2 workers (ratio_pool_w2_w1 is the ratio of the two
   medians; pool_rounds_ratio each round's w2/w1).
2. deploy.serial (one process: envs + in-process TFM + PPO) for --steps env steps: serial_steps_s.
3. deploy.local with 1 and 2 workers (router in the launcher, learner, one actor) for the same steps and
   PPO settings: local_w1_steps_s, local_w2_steps_s; the 2-worker run again with 2 actors: local_w2_a2_steps_s.
   steps_1m_h_a1 / steps_1m_h_a2: hours for 1M env steps at those rates with 1 / 2 actors, steps_1m_h the
   better of the two; learner_cpu_ms_per_step: the learner's CPU per trained env step (steady window, 1 actor);
   dropped_lag_share_a1 / _a2: share of the frames the learner received that it dropped as too old. From the w2
   run, busy_fraction_w2 (share of the workers'
   wall time spent serving requests, from their metrics) and cpu_share (CPU seconds per role from
   /proc/<pid>/stat; "router" is the launcher process, which runs the router). Busy fraction is wall time per
   request (decode + TFM + reply) over wall time: a worker waiting for a core counts as busy, so compare it with
   worker_cpu_fraction_w2 (CPU seconds per worker per second). valid_share_w2: share of steps passing the
   endpoint check; certified_share_w2: share of those the certificate decided; nlp_share_*: share of all steps
   the NLP decided (TensorBoard's tfm/stage/nlp). Certificate on and run by the actors (the
   defaults).
4. deploy.local with 2 workers and --no-certificate (every valid step solved, as before the certificate):
   local_w2_nocert_steps_s, and ratio_cert_nocert = local_w2_steps_s / local_w2_nocert_steps_s; with
   --no-actor-certificate (the workers certify): local_w2_workercert_steps_s.
5. deploy.local with 2 workers in `--regime dynamic` (T = 0.12 s, μ = 0.15: friction binds, the refutation and
   the certificate's path LPs decide most steps): local_w2_dynamic_steps_s, dynamic_over_default_steps_s (its
   ratio to local_w2_steps_s, the same command otherwise) and dynamic_nlp_share (share of the endpoint-passing
   training steps that the NLP decided, tfm/stage/nlp over the endpoint-passing share).

Every steps/s is steady-state *training* throughput: env steps trained on between the first and the last PPO
update divided by the time between them (from TensorBoard event times for serial, from the learner for local),
so start-up (imports, TFM builds) and the first batch are excluded and serial and local are comparable. The
local runs train the shipped recipe (deploy.local's default preset: three boxes, Np drawn from 400/500/600, 5
epochs, row minibatches, 2,048 frames per update) without the final evaluation. The policy starts from --set
(default: nearest-pile footholds and small steps, so that ~40 % of proposals reach the NLP; with the plain
initialisation ~2 % do and the pool hardly matters). `other_load_cores` is CPU used on the
machine by processes outside the bench during each phase. The last line is JSON.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time

from bench.pool import bench as pool_bench
from common.lifecycle import machine_busy_seconds
from bench.requests import nlp_requests
from common.bus import free_endpoint, router

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
POLICY_SET = ["policy.init_selector_loc=-1.2", "policy.init_log_std=-1.6"]


def _children_cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def _run(cmd: list[str], timeout: float) -> tuple[float, float]:
    """Run `python -m ...`; (wall s, cores used on the machine by other programs meanwhile). Our own CPU is the
    child's and its descendants' (all reaped: RUSAGE_CHILDREN). Raises on a non-zero exit."""
    env = dict(os.environ, PYTHONPATH=ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""))
    t0, busy0, ours0 = time.perf_counter(), machine_busy_seconds(), _children_cpu()
    r = subprocess.run([sys.executable, "-m", *cmd], env=env, capture_output=True, text=True, timeout=timeout)
    if r.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd[:1])} exited {r.returncode}:\n{r.stdout[-2000:]}\n{r.stderr[-3000:]}")
    wall = time.perf_counter() - t0
    other = (machine_busy_seconds() - busy0) - (_children_cpu() - ours0)
    return wall, max(0.0, other / wall)


def _events(run_dir: str, tag: str) -> list:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = []
    for f in os.listdir(run_dir):
        if f.startswith("events.out.tfevents"):
            ea = EventAccumulator(os.path.join(run_dir, f), size_guidance={"scalars": 0})
            ea.Reload()
            events += ea.Scalars(tag)
    return sorted(events, key=lambda e: e.wall_time)


def _values(run_dir: str, tag: str) -> list[float]:
    return [e.value for e in _events(run_dir, tag)]


def _event_rate(run_dir: str, tag: str = "loss/policy") -> float:
    """(last step - first step) / (last wall time - first wall time) of a TensorBoard scalar."""
    events = _events(run_dir, tag)
    return (events[-1].step - events[0].step) / (events[-1].wall_time - events[0].wall_time)


def measure_pool(n_requests: int, concurrency: int, rounds: int) -> dict:
    """The pool alone, 1 and 2 workers alternately for `rounds` rounds (this machine is shared and noisy); each
    pool size's median round is reported, all rounds are kept."""
    requests = nlp_requests(n_requests)
    endpoint = free_endpoint()
    runs: dict[int, list[dict]] = {1: [], 2: []}
    with router(endpoint) as hub:
        for k in range(rounds):
            for m in (1, 2):
                runs[m].append(r := pool_bench(endpoint, m, requests, concurrency, hub=hub, closed_form_tried=True))
                print(f"[pipeline] pool round {k + 1}/{rounds} w{m}: {r['req_s']:.1f} req/s "
                      f"(other load {r['other_load_cores']:.2f} cores)", flush=True)
    out = {m: sorted(rs, key=lambda r: r["req_s"])[len(rs) // 2] for m, rs in runs.items()}
    for m, rs in runs.items():
        out[m]["rounds_req_s"] = [round(r["req_s"], 1) for r in rs]
    return out


def measure_serial(a, tmp: str) -> dict:
    cmd = ["deploy.serial", "--feasibility", "tfm", "--env", a.env, "--total-steps", str(a.steps),
           "--frames-per-batch", str(a.frames_per_batch), "--num-envs", str(a.envs), "--logdir", tmp,
           "--name", "serial", "--quiet", "--threads", str(a.serial_threads), "--set", *a.set]
    wall, other = _run(cmd, timeout=1200)
    rate = _event_rate(os.path.join(tmp, "serial"))
    print(f"[pipeline] serial: {rate:.1f} steps/s ({wall:.0f} s wall, other load {other:.2f} cores)", flush=True)
    return {"steps_s": rate, "wall_s": wall, "other_load_cores": other}


def measure_local(a, tmp: str, workers: int, *flags: str, tag: str = "", actors: int = 1) -> dict:
    name = f"local_w{workers}{tag}"
    cmd = ["deploy.local", "--feasibility", "tfm", "--env", a.env, "--actors", str(actors), "--workers",
           str(workers), "--envs-per-actor", str(a.envs), "--total-steps", str(a.steps), "--frames-per-batch",
           str(a.frames_per_batch), "--logdir", tmp, "--name", name, "--quiet", "--final-eval", "0", *flags,
           "--set", *a.set]
    wall, other = _run(cmd, timeout=1200)
    s = json.load(open(os.path.join(tmp, name, "local_summary.json")))
    st = s["steady"]
    print(f"[pipeline] local w{workers}{tag}: {st['train_steps_s']:.1f} steps/s, workers busy "
          f"{st['busy_fraction']:.2f}, cores {json.dumps({k: round(v, 2) for k, v in st['cores'].items()})}",
          flush=True)
    run_dir = os.path.join(tmp, name)
    valid = [sum(v) for v in zip(*(_values(run_dir, f"feasibility/{r}") for r in ("ok", "dynamics", "time_limit")))]
    nlp, cert = _values(run_dir, "tfm/stage/nlp"), _values(run_dir, "tfm/certified_share")
    refuted = _values(run_dir, "tfm/stage/refutation")
    learner = s["learner"]
    return {"steps_s": st["train_steps_s"], "busy_fraction": st["busy_fraction"], "cpu_s": st["cpu_s"],
            "cores": st["cores"], "cpu_share": st["cpu_share"], "wall_s": wall,
            "valid_share": sum(valid) / len(valid), "nlp_share": sum(nlp) / max(len(nlp), 1),
            "certified_share": sum(cert) / max(len(cert), 1), "refuted_share": sum(refuted) / max(len(refuted), 1),
            "dropped_lag": learner.get("dropped_lag"),
            "dropped_lag_share": learner.get("dropped_lag", 0) / max(learner.get("frames_received", 0), 1),
            "learner_cpu_ms_per_step": 1e3 * st["cores"]["learner"] / st["train_steps_s"], "other_load_cores": other}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.pipeline", description=__doc__.split("\n\n")[0])
    p.add_argument("--steps", type=int, default=10240, help="env steps per serial / local run")
    p.add_argument("--frames-per-batch", type=int, default=2048,
                   help="frames per PPO update (default %(default)s, the shipped recipe's)")
    p.add_argument("--envs", type=int, default=8, help="envs per actor (and of the serial run)")
    p.add_argument("--env", default="E1", help="terrain of the serial and local runs (default %(default)s)")
    p.add_argument("--pool-requests", type=int, default=400, help="requests (that need the NLP) per pool round")
    p.add_argument("--concurrency", type=int, default=16, help="requests outstanding in the pool replay")
    p.add_argument("--pool-rounds", type=int, default=3, help="alternating 1- and 2-worker pool measurements")
    p.add_argument("--serial-threads", type=int, default=1,
                   help="torch threads of deploy.serial (0: torch's default; the local learner uses 1)")
    p.add_argument("--set", nargs="*", default=POLICY_SET, metavar="SECTION.FIELD=VALUE",
                   help="initial policy / PPO overrides for serial and local runs (default %(default)s)")
    a = p.parse_args(argv)
    t0 = time.perf_counter()
    pool = measure_pool(a.pool_requests, a.concurrency, a.pool_rounds)
    with tempfile.TemporaryDirectory(prefix="bench_pipeline_") as tmp:
        serial = measure_serial(a, tmp)
        local = {m: measure_local(a, tmp, m) for m in (1, 2)}
        a2 = measure_local(a, tmp, 2, tag="_a2", actors=2)
        nocert = measure_local(a, tmp, 2, "--no-certificate", tag="_nocert")
        workercert = measure_local(a, tmp, 2, "--no-actor-certificate", tag="_workercert")
        dynamic = measure_local(a, tmp, 2, "--regime", "dynamic", tag="_dynamic")
    w1, w2 = local[1], local[2]
    out = {
        "pool_w1_req_s": round(pool[1]["req_s"], 1), "pool_w2_req_s": round(pool[2]["req_s"], 1),
        "serial_steps_s": round(serial["steps_s"], 1),
        "local_w1_steps_s": round(w1["steps_s"], 1), "local_w2_steps_s": round(w2["steps_s"], 1),
        "local_w2_nocert_steps_s": round(nocert["steps_s"], 1),
        "local_w2_workercert_steps_s": round(workercert["steps_s"], 1),
        "ratio_cert_nocert": round(w2["steps_s"] / nocert["steps_s"], 3),
        "local_w2_a2_steps_s": round(a2["steps_s"], 1),
        "steps_1m_h": round(1e6 / max(w2["steps_s"], a2["steps_s"]) / 3600, 2),
        "steps_1m_h_a1": round(1e6 / w2["steps_s"] / 3600, 2), "steps_1m_h_a2": round(1e6 / a2["steps_s"] / 3600, 2),
        "learner_cpu_ms_per_step": round(w2["learner_cpu_ms_per_step"], 3),
        "learner_cpu_ms_per_step_a2": round(a2["learner_cpu_ms_per_step"], 3),
        "dropped_lag_share_a1": round(w2["dropped_lag_share"], 3),
        "dropped_lag_share_a2": round(a2["dropped_lag_share"], 3),
        "cores_a2": {k: round(v, 3) for k, v in a2["cores"].items()},
        "local_w2_dynamic_steps_s": round(dynamic["steps_s"], 1),
        "dynamic_over_default_steps_s": round(dynamic["steps_s"] / w2["steps_s"], 3),
        "dynamic_nlp_share": round(dynamic["nlp_share"] / max(dynamic["valid_share"], 1e-9), 4),
        "dynamic_refuted_share": round(dynamic["refuted_share"] / max(dynamic["valid_share"], 1e-9), 4),
        "nlp_share_nocert": round(nocert["nlp_share"], 3),
        "certified_share_w2": round(w2["certified_share"], 4),
        "valid_share_w2": round(w2["valid_share"], 3),
        "cpu_share_nocert": {k: round(v, 3) for k, v in nocert["cpu_share"].items()},
        "cores_nocert": {k: round(v, 3) for k, v in nocert["cores"].items()},
        "busy_fraction_w2": round(w2["busy_fraction"], 3),
        "cpu_share": {k: round(v, 3) for k, v in w2["cpu_share"].items()},
        "cores_w2": {k: round(v, 3) for k, v in w2["cores"].items()},
        "ratio_pool_w2_w1": round(pool[2]["req_s"] / pool[1]["req_s"], 3),
        "pool_rounds_req_s": {m: pool[m]["rounds_req_s"] for m in (1, 2)},
        "pool_rounds_ratio": [round(b / a, 3) for a, b in zip(pool[1]["rounds_req_s"], pool[2]["rounds_req_s"])],
        "pool_bench_cpu_ms_per_req": {m: round(pool[m]["bench_cpu_ms_per_req"], 3) for m in (1, 2)},
        "pool_worker_cpu_ms_per_req": {m: round(pool[m]["worker_cpu_ms_per_req"], 3) for m in (1, 2)},
        "ratio_local_w2_w1": round(w2["steps_s"] / w1["steps_s"], 3),
        "ratio_local_w2_serial": round(w2["steps_s"] / serial["steps_s"], 3),
        "ratio_local_w1_serial": round(w1["steps_s"] / serial["steps_s"], 3),
        "ratio_local_w2_steps_pool_w2_req": round(w2["steps_s"] / pool[2]["req_s"], 3),
        "worker_cpu_fraction_w2": round(w2["cores"]["worker"] / 2, 3),
        "nlp_share_w2": round(w2["nlp_share"], 3),
        "dropped_lag_frames": {1: w1["dropped_lag"], 2: w2["dropped_lag"]},
        "other_load_cores": {"pool_w1": round(pool[1]["other_load_cores"], 2),
                             "pool_w2": round(pool[2]["other_load_cores"], 2),
                             "serial": round(serial["other_load_cores"], 2),
                             "local_w1": round(w1["other_load_cores"], 2),
                             "local_w2": round(w2["other_load_cores"], 2),
                             "local_w2_a2": round(a2["other_load_cores"], 2),
                             "local_w2_nocert": round(nocert["other_load_cores"], 2),
                             "local_w2_workercert": round(workercert["other_load_cores"], 2),
                             "local_w2_dynamic": round(dynamic["other_load_cores"], 2)},
        "settings": {"steps": a.steps, "frames_per_batch": a.frames_per_batch, "envs": a.envs,
                     "env": a.env, "set": a.set, "serial_threads": a.serial_threads,
                     "pool_requests": a.pool_requests, "concurrency": a.concurrency, "pool_rounds": a.pool_rounds},
        "bench_wall_s": round(time.perf_counter() - t0, 1), "load_avg_1min": round(os.getloadavg()[0], 2),
    }
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Synthetic but realistically shaped experience for tests and benchmarks of the learner (no environment needed).

Fields are random pile sets in the normalised square with their true kNN graph; frames of one episode share
their field, as in real data. The layout is TorchRL's collector layout: a TensorDict of batch [n_envs, T], each
row one environment's consecutive steps (several episodes), with the observation at the root and ("next", ...)
holding the next observation, reward, done, terminated and truncated.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict

from common.observation import ACTION_DIM, KNN, PROPRIO_DIM


def make_field(n_piles: int, max_piles: int, gen: torch.Generator) -> dict[str, torch.Tensor]:
    """One padded field: piles (P, 3), pile_mask (P,), knn (P, 5) (padding rows point at themselves)."""
    xy = torch.rand(n_piles, 2, generator=gen) * 2 - 1
    piles = torch.zeros(max_piles, 3)
    piles[:n_piles, :2] = xy
    piles[:n_piles, 2] = 0.3 * torch.randn(n_piles, generator=gen)
    d = torch.cdist(xy, xy)
    d.fill_diagonal_(float("inf"))
    knn = torch.arange(max_piles).unsqueeze(-1).repeat(1, KNN)
    knn[:n_piles] = d.topk(KNN, largest=False).indices
    mask = torch.zeros(max_piles, dtype=torch.bool)
    mask[:n_piles] = True
    return {"piles": piles, "pile_mask": mask, "knn": knn}


def local_view(field: dict[str, torch.Tensor], centres: torch.Tensor, n_local: int):
    """local_idx (3, L) and local_rel (3, L, 3) of the L piles nearest to each of the 3 `centres` (3, 2)."""
    n = int(field["pile_mask"].sum())
    xy = field["piles"][:n, :2]
    d = torch.cdist(centres, xy)  # (3, n)
    idx = d.topk(n_local, largest=False).indices  # nearest first
    rel = field["piles"][idx] - torch.cat([centres, torch.zeros(3, 1)], -1).unsqueeze(1)
    return idx, rel * 10.0


def synthetic_batch(
    n_envs: int = 8,
    T: int = 256,
    episodes_per_env: int = 3,
    n_piles: int | tuple[int, ...] = 600,
    max_piles: int = 600,
    n_local: int = 16,
    seed: int = 0,
    actor=None,
) -> TensorDict:
    """A [n_envs, T] batch; each row holds `episodes_per_env` episodes of random lengths, each on its own field
    of `n_piles` piles (several values: each episode draws one, as EnvConfig.piles_draw does). With `actor`,
    actions and their log-probabilities come from it (as a collector would write them)."""
    draw = (n_piles,) if isinstance(n_piles, int) else tuple(n_piles)
    gen = torch.Generator().manual_seed(seed)
    rows = []
    next_field_id = 1 + seed * 1_000_003
    for _ in range(n_envs):
        cuts = torch.sort(torch.randperm(T - 1, generator=gen)[: episodes_per_env - 1] + 1).values.tolist()
        bounds = [0] + cuts + [T]
        frames, nexts = [], []
        for e in range(len(bounds) - 1):
            length = bounds[e + 1] - bounds[e]
            np_ = draw[int(torch.randint(len(draw), (1,), generator=gen))] if len(draw) > 1 else draw[0]
            field = make_field(np_, max_piles, gen)
            fid = next_field_id
            next_field_id += 1
            # a random walk of the body over length + 1 poses
            walk = torch.cumsum(0.04 * torch.randn(length + 1, 2, generator=gen), 0) + 0.5 * (
                torch.rand(2, generator=gen) * 2 - 1
            )
            obs = []
            for t in range(length + 1):
                centres = walk[t] + 0.2 * torch.randn(3, 2, generator=gen)
                idx, rel = local_view(field, centres, n_local)
                obs.append(
                    {
                        **field,
                        "field_id": torch.tensor([fid]),
                        "local_idx": idx,
                        "local_rel": rel,
                        "proprio": torch.randn(PROPRIO_DIM, generator=gen),
                    }
                )
            ob = TensorDict({k: torch.stack([o[k] for o in obs]) for k in obs[0]}, [length + 1])
            done = torch.zeros(length, 1, dtype=torch.bool)
            done[-1] = True
            terminated = done.clone() if e % 2 == 0 else torch.zeros_like(done)
            truncated = done & ~terminated
            nx = ob[1:].clone()
            nx["reward"] = -torch.rand(length, 1, generator=gen)
            nx["reward"][-1] += 10.0 * terminated[-1].float()
            nx["done"], nx["terminated"], nx["truncated"] = done, terminated, truncated
            frames.append(ob[:-1])
            nexts.append(nx)
        root = torch.cat(frames)
        root["next"] = torch.cat(nexts)
        rows.append(root)
    batch = torch.stack(rows)  # [n_envs, T]
    batch["done"] = torch.zeros(n_envs, T, 1, dtype=torch.bool)
    batch["terminated"] = torch.zeros(n_envs, T, 1, dtype=torch.bool)
    batch["truncated"] = torch.zeros(n_envs, T, 1, dtype=torch.bool)
    if actor is None:
        batch["action"] = torch.rand(n_envs, T, ACTION_DIM, generator=gen) * 1.8 - 0.9
        batch["action_log_prob"] = torch.zeros(n_envs, T)
    else:
        with torch.no_grad():
            actor(batch)
    return batch

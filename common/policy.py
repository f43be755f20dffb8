"""Policy and value networks of §3.4 / Fig. 2, shared by the learner and the actors.

Structure (one forward, batch of N frames):

1. **Encode each distinct field once.** The pile field is constant within an episode, so a batch of N frames holds
   only a few distinct fields. `FieldEncoder` finds them with `torch.unique(field_id, return_inverse=True)`, runs
   the GAT on those U ≪ N fields only, and indexes the results back to the frames. This is what makes the learner
   fast enough: the GAT over 600 piles costs ~100× the rest of the network.
2. **GAT (eq. 13–15).** Node feature = normalised pile coordinate (3). Neighbourhood N_i = {i} ∪ the 5 kNN of the
   observation's "knn" (fixed k, gathered, no dense N×N attention). Each of K heads scores
   e_ij = LeakyReLU(a^T [W h_i || W h_j]), normalises with a softmax over N_i, and the heads' weighted sums are
   averaged (eq. 13) before the activation (ELU). Padded nodes are masked out of every neighbourhood and their
   outputs are zeroed, so they never influence real nodes.
3. **Readout.**
   - Global context: masked mean and masked max of the node embeddings. Both are invariant to pile order and to
     the amount of padding.
   - Per swing leg: the node embeddings at the leg's "local_idx" (its L nearest piles, nearest first) together
     with their "local_rel" offsets go through a small shared MLP; the L results are concatenated *in
     nearest-first order* and mapped to a per-leg feature. We keep the order instead of max-pooling the set
     because the foothold selector of eq. (3) picks a pile by its distance *rank* around the box centre: the
     rank is exactly what a symmetric pool would throw away. The order is defined by distance, not by the pile
     storage order, so the readout stays invariant to permutations of the piles.
4. **Heads.** FC1–FC3 (tanh) take [global context, proprio, leg features]. O1 gives the mean of (ΔCoM, Δroll,
   Δpitch) (5). FC4 takes [FC3 output, O1 output, leg features] (the next posture decides where the feet can
   land, §3.4) and O2 gives the means of the 3 foothold selectors. The scale σ is a standalone learned
   parameter (`AddStateIndependentNormalScale`), i.e. a state-independent diagonal Gaussian as in the paper.
5. **Bounded actions: TanhNormal**, as TorchRL's ppo_mujoco. The environment's action space is the open box
   (-1, 1)^8; a tanh-squashed Gaussian has exactly that support, so the stored action is the one executed and its
   log-probability is exact (a clamped Normal would store out-of-range actions, or put point masses at ±1 whose
   density the loss then gets wrong, and a selector of exactly +1 maps to an out-of-range rank in eq. (3)). Cost:
   the entropy has no closed form; ClipPPOLoss estimates it by one reparameterised sample. The deterministic
   action (evaluation) is tanh(μ).
6. **Value network**: by default the same design with separate weights (`critic_shares_encoder=False`), so the
   value regression, whose targets are an order of magnitude larger than the advantages, cannot disturb the
   policy's pile features. `critic_shares_encoder=True` instead reads the actor's GAT through a detached view
   (the critic then trains only its own MLP), which saves the critic's GAT backward: ~20 % of an update.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from tensordict.nn import AddStateIndependentNormalScale, TensorDictModule
from torch import nn
from torch.nn import functional as F
from torchrl.data import Bounded, Composite
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import ProbabilisticActor, TanhNormal, ValueOperator

from common.config import PolicyConfig
from common.observation import ACTION_DIM, KNN, N_MOTION, PROPRIO_DIM

OBS_KEYS: tuple[str, ...] = ("piles", "pile_mask", "knn", "field_id", "local_idx", "local_rel", "proprio")
"""Observation entries the networks read, in the order of their forward arguments."""
N_SWING = 3


def _mlp_init(module: nn.Module, gain: float = 1.0) -> None:
    for m in module.modules():
        if isinstance(m, nn.Linear):
            nn.init.orthogonal_(m.weight, gain)
            if m.bias is not None:
                nn.init.zeros_(m.bias)


class GATLayer(nn.Module):
    """One multi-head graph-attention layer over a fixed-k neighbourhood (eq. 13–15), heads averaged."""

    def __init__(self, in_dim: int, out_dim: int, heads: int, negative_slope: float = 0.2):
        super().__init__()
        self.heads, self.out_dim, self.negative_slope = heads, out_dim, negative_slope
        self.lin = nn.Linear(in_dim, heads * out_dim, bias=False)  # W^k for all k
        self.att_dst = nn.Parameter(torch.empty(heads, out_dim))  # a^k restricted to W h_i
        self.att_src = nn.Parameter(torch.empty(heads, out_dim))  # a^k restricted to W h_j
        self.bias = nn.Parameter(torch.zeros(out_dim))
        nn.init.xavier_uniform_(self.lin.weight)
        nn.init.xavier_uniform_(self.att_dst)
        nn.init.xavier_uniform_(self.att_src)

    def forward(self, h: torch.Tensor, gidx: torch.Tensor, nbr_valid: torch.Tensor, full: bool = False
                ) -> torch.Tensor:
        """h (U, P, F) node features; gidx (U·P·M,) flat neighbour rows into h.view(U·P, F) (each node's M
        neighbours, self first); nbr_valid (U, P, M) bool; full: every entry of nbr_valid is True (skips the
        mask). Returns the pre-activation output (U, P, D).

        Computed in the input space, which is exact because everything is linear in W^k h_j:
        a^T W^k h_j = (W^k^T a) · h_j and (1/K) Σ_k Σ_j α_ij^k W^k h_j = (1/K) Σ_k W^k (Σ_j α_ij^k h_j).
        Only the F-dim inputs of the neighbours are gathered, never the K·D-dim transformed features: 4–40× less
        memory traffic, which is what this layer costs on a CPU."""
        U, P, M = nbr_valid.shape
        H, D = self.heads, self.out_dim
        F_in = h.shape[-1]
        W = self.lin.weight.view(H, D, F_in)
        v = torch.cat([torch.einsum("hdf,hd->fh", W, self.att_dst), torch.einsum("hdf,hd->fh", W, self.att_src)], 1)
        s = h @ v  # (U, P, 2H): a^T [W h_i || ·] and a^T [· || W h_j] for every node
        s_dst, s_src = s[..., :H], s[..., H:]
        s_j = s_src.reshape(U * P, H).index_select(0, gidx).view(U, P, M, H)
        e = s_dst.unsqueeze(2) + s_j
        e = torch.maximum(e, self.negative_slope * e)  # LeakyReLU (slope < 1), eq. (15)
        if not full:  # padded fields: no attention to padding (a full field has nothing to mask)
            e = e.masked_fill(~nbr_valid.unsqueeze(-1), float("-inf"))
        alpha = torch.softmax(e, dim=2)  # eq. (14), over the neighbourhood
        h_j = h.reshape(U * P, F_in).index_select(0, gidx).view(U, P, M, F_in)
        agg = alpha.transpose(-1, -2) @ h_j  # (U, P, H, F): Σ_j α_ij^k h_j
        w_cat = W.permute(0, 2, 1).reshape(H * F_in, D)
        out = agg.reshape(U, P, H * F_in) @ w_cat / H  # (1/K) Σ_k W^k (…), eq. (13)
        return out + self.bias


class FieldEncoder(nn.Module):
    """GAT over each distinct pile field of a batch, plus the order-invariant readouts.

    Returns per frame: the global context (N, 2D) (masked mean ‖ masked max of the node embeddings) and the
    per-swing-leg features (N, 3, leg_dim)."""

    def __init__(self, cfg: PolicyConfig):
        super().__init__()
        self.cfg = cfg
        dims = [3] + [cfg.gat_dim] * cfg.gat_layers
        self.layers = nn.ModuleList(
            GATLayer(dims[i], dims[i + 1], cfg.gat_heads, cfg.gat_negative_slope) for i in range(cfg.gat_layers)
        )
        D = cfg.gat_dim
        self.local_mlp = nn.Sequential(nn.Linear(D + 3, cfg.local_dim), nn.ELU())
        self.leg_lin = nn.Linear(cfg.n_local * cfg.local_dim, cfg.leg_dim)
        _mlp_init(self.local_mlp, math.sqrt(2))
        _mlp_init(self.leg_lin, 1.0)
        self.dedup_fields = True
        """Encode each distinct field once (always, in use); False encodes every frame's field (benchmarks)."""
        self.cache_fields = 0
        """Inference only: keep the node embeddings and global readouts of up to this many recent fields across
        calls, keyed by field_id (0: off). An actor steps the same few fields for whole episodes, so this skips
        the GAT on nearly every step. Used only with gradients off; `clear_cache` (called by
        `load_actor_weights`) drops it."""
        self._cache: dict[int, tuple[torch.Tensor, torch.Tensor]] = {}

    def clear_cache(self) -> None:
        self._cache.clear()

    def _encode(self, uniq, first, piles, mask_u, knn) -> tuple[torch.Tensor, torch.Tensor]:
        """(U, P, D) node embeddings of the distinct fields and their global readouts (U, 2D), from the cache
        where it holds them."""
        if not self.cache_fields or torch.is_grad_enabled():
            h = self.nodes(piles[first], mask_u, knn[first])
            return h, self._global(h, mask_u)
        ids = uniq.tolist()
        missing = [i for i, f in enumerate(ids) if f not in self._cache]
        if missing:
            m = torch.tensor(missing, dtype=torch.long)
            fresh = self.nodes(piles[first[m]], mask_u[m], knn[first[m]])
            glob = self._global(fresh, mask_u[m])
            for j, i in enumerate(missing):
                self._cache[ids[i]] = (fresh[j], glob[j])
        for f in ids:  # least recently used last out: re-insert what this call uses
            self._cache[f] = self._cache.pop(f)
        h = torch.stack([self._cache[f][0] for f in ids])
        glob = torch.stack([self._cache[f][1] for f in ids])
        while len(self._cache) > max(self.cache_fields, len(ids)):
            self._cache.pop(next(iter(self._cache)))
        return h, glob

    @staticmethod
    def _global(h: torch.Tensor, mask_u: torch.Tensor) -> torch.Tensor:
        """(U, 2D): masked mean ‖ masked max of each field's node embeddings."""
        mf = mask_u.unsqueeze(-1).to(h.dtype)
        mean = (h * mf).sum(1) / mf.sum(1).clamp_min(1.0)
        mx = h.masked_fill(~mask_u.unsqueeze(-1), float("-inf")).amax(1)
        return torch.cat([mean, mx], dim=-1)

    @property
    def global_dim(self) -> int:
        return 2 * self.cfg.gat_dim

    def nodes(self, piles: torch.Tensor, mask: torch.Tensor, knn: torch.Tensor) -> torch.Tensor:
        """Node embeddings (U, P, D) of U fields; padding rows are zero.

        Fields whose real piles come first (as `PileMDP` lays them out: mask = [True] * n + [False] * (P − n)) and
        whose neighbours are all real are encoded unpadded, one group per pile count n, and padded back with
        zeros: the same embeddings (padding never reaches a real node) without computing or masking the P − n
        padding nodes, 17 % of the work when Np is drawn from 400/500/600 with P = 600. Any other layout takes
        the masked pass over all P nodes."""
        U, P, _ = piles.shape
        n = mask.sum(1)
        sizes = n.tolist()
        if U and 0 < min(sizes) < P and bool((mask == (torch.arange(P, device=mask.device) < n[:, None])).all()):
            groups = [(size, (n == size).nonzero().squeeze(1)) for size in sorted(set(sizes))]
            if all(int(knn[idx, :size].max()) < size for size, idx in groups):
                parts = [F.pad(self._nodes(piles[idx, :size], None, knn[idx, :size]), (0, 0, 0, P - size))
                         for size, idx in groups]
                order = torch.cat([idx for _, idx in groups]).argsort()
                return torch.cat(parts).index_select(0, order)
        return self._nodes(piles, mask, knn)

    def _nodes(self, piles: torch.Tensor, mask: torch.Tensor | None, knn: torch.Tensor) -> torch.Tensor:
        """The GAT layers over U fields of P nodes; mask None: every node is real (nothing to mask)."""
        U, P, _ = piles.shape
        self_idx = torch.arange(P, device=piles.device).view(1, P, 1).expand(U, P, 1)
        nbr = torch.cat([self_idx, knn.long()], dim=-1)  # (U, P, 1 + k)
        gidx = (nbr + P * torch.arange(U, device=piles.device).view(U, 1, 1)).reshape(-1)
        full = mask is None or bool(mask.all())  # no padding: the masking below would change nothing
        if full:
            nbr_valid = torch.ones(nbr.shape, dtype=torch.bool, device=piles.device)  # its shape only
            h = piles
        else:
            nbr_valid = mask.reshape(-1)[gidx].view(nbr.shape) & mask.unsqueeze(-1)
            nbr_valid[..., 0] = True  # self always: a padded node's softmax stays finite (its output is zeroed)
            m, zero = mask.unsqueeze(-1), piles.new_zeros(())
            h = torch.where(m, piles, zero)  # `where`, not a product: NaN padding cannot leak
        for layer in self.layers:
            h = F.elu(layer(h, gidx, nbr_valid, full))
            h = h if full else torch.where(m, h, zero)
        return h

    def forward(self, piles, pile_mask, knn, field_id, local_idx, local_rel):
        """All inputs flattened to one batch dim N. Returns (global (N, 2D), legs (N, 3, leg_dim))."""
        N = piles.shape[0]
        fid = field_id.reshape(N)
        if self.dedup_fields:
            uniq, inv = torch.unique(fid, return_inverse=True)
        else:
            uniq, inv = fid, torch.arange(N, device=fid.device)
        U = uniq.shape[0]
        first = torch.full((U,), N, dtype=torch.long, device=fid.device)
        first.scatter_reduce_(0, inv, torch.arange(N, device=fid.device), reduce="amin")
        mask_u = pile_mask[first].bool()
        h, glob = self._encode(uniq, first, piles, mask_u, knn)  # the GAT runs once per distinct field
        glob = glob[inv]  # (N, 2D)

        # Per swing leg: local_mlp([node embedding, local_rel]) of each of its L nearest piles. The MLP's linear
        # layer is split, W [e; r] = W_e e + W_r r, and W_e applied to the U·P nodes before the gather (not to
        # the N·3·L gathered copies): the same function, a 7× smaller matmul and half the gathered width.
        L = local_idx.shape[-1]
        U, P, D = h.shape
        flat = (inv.unsqueeze(-1) * P + local_idx.long().reshape(N, N_SWING * L)).reshape(-1)  # rows of (U·P)
        lin = self.local_mlp[0]
        node_part = (h.reshape(U * P, D) @ lin.weight[:, :D].T).index_select(0, flat)
        pre = node_part.view(N, N_SWING, L, -1) + local_rel @ lin.weight[:, D:].T + lin.bias
        valid = mask_u.reshape(-1).index_select(0, flat).view(N, N_SWING, L, 1).to(h.dtype)
        feat = self.local_mlp[1:](pre) * valid  # (N, 3, L, local_dim)
        legs = F.elu(self.leg_lin(feat.flatten(-2)))  # nearest-first concatenation → (N, 3, leg_dim)
        return glob, legs


def _flatten_obs(piles, pile_mask, knn, field_id, local_idx, local_rel, proprio):
    lead = proprio.shape[:-1]
    N = int(math.prod(lead))
    P = piles.shape[-2]
    L = local_idx.shape[-1]
    return lead, (
        piles.reshape(N, P, 3),
        pile_mask.reshape(N, P),
        knn.reshape(N, P, KNN),
        field_id.reshape(N),
        local_idx.reshape(N, N_SWING, L),
        local_rel.reshape(N, N_SWING, L, 3),
        proprio.reshape(N, -1),
    )


def _trunk(in_dim: int, cells: tuple[int, ...]) -> nn.Sequential:
    layers: list[nn.Module] = []
    for c in cells:
        layers += [nn.Linear(in_dim, c), nn.Tanh()]
        in_dim = c
    return nn.Sequential(*layers)


class PolicyNet(nn.Module):
    """Observation → action mean μ (…, 8) (pre-tanh location of the TanhNormal)."""

    def __init__(self, cfg: PolicyConfig | None = None):
        super().__init__()
        cfg = cfg or PolicyConfig()
        self.cfg = cfg
        self.encoder = FieldEncoder(cfg)
        legs = N_SWING * cfg.leg_dim
        self.trunk = _trunk(self.encoder.global_dim + PROPRIO_DIM + legs, cfg.trunk_cells)  # FC1..FC3
        self.o1 = nn.Linear(cfg.trunk_cells[-1], N_MOTION)
        self.fc4 = _trunk(cfg.trunk_cells[-1] + N_MOTION + legs, (cfg.fc4_cells,))
        self.o2 = nn.Linear(cfg.fc4_cells, ACTION_DIM - N_MOTION)
        _mlp_init(self.trunk, 1.0)
        _mlp_init(self.fc4, 1.0)
        # Small output layers: the initial policy is centred (μ ≈ 0) whatever the observation.
        _mlp_init(self.o1, 0.01)
        _mlp_init(self.o2, 0.01)
        nn.init.constant_(self.o2.bias, cfg.init_selector_loc)

    def features(self, *obs):
        lead, (piles, mask, knn, fid, lidx, lrel, proprio) = _flatten_obs(*obs)
        glob, legs = self.encoder(piles, mask, knn, fid, lidx, lrel)
        return lead, glob, legs.flatten(-2), proprio

    def forward(self, piles, pile_mask, knn, field_id, local_idx, local_rel, proprio):
        lead, glob, legs, proprio = self.features(piles, pile_mask, knn, field_id, local_idx, local_rel, proprio)
        z = self.trunk(torch.cat([glob, proprio, legs], dim=-1))
        motion = self.o1(z)
        selectors = self.o2(self.fc4(torch.cat([z, motion, legs], dim=-1)))
        return torch.cat([motion, selectors], dim=-1).reshape(*lead, ACTION_DIM)


class ValueNet(nn.Module):
    """Observation → state value V(s) (…, 1). Same design as PolicyNet's encoder and trunk, its own weights
    unless `shared` (a PolicyNet) is given: then the GAT readout comes from `shared.encoder`, detached.

    The output is de-normalised: V = μ + σ · (w·z + b), with (μ, σ) running statistics of the value targets
    (buffers, updated by the learner through `update_target_stats`, PopArt-style: w, b are rescaled so that no
    output changes when the statistics do). Returns here are O(−100) (−2 per rejected step, γ = 0.99), which an
    output layer starting at 0 and moving ~lr per Adam step would take thousands of updates to fit."""

    def __init__(self, cfg: PolicyConfig | None = None, shared: PolicyNet | None = None):
        super().__init__()
        cfg = cfg or PolicyConfig()
        self.cfg = cfg
        if shared is None:
            self.encoder = FieldEncoder(cfg)
            self._shared = None
        else:
            self.encoder = None
            self._shared = [shared]  # a list: not registered, so the critic owns no actor parameter
        enc_global = 2 * cfg.gat_dim
        self.trunk = _trunk(enc_global + PROPRIO_DIM + N_SWING * cfg.leg_dim, cfg.trunk_cells)
        self.out = nn.Linear(cfg.trunk_cells[-1], 1)
        _mlp_init(self.trunk, 1.0)
        _mlp_init(self.out, 1.0)
        self.register_buffer("target_mean", torch.zeros(1))
        self.register_buffer("target_sq", torch.ones(1))
        self.register_buffer("target_updates", torch.zeros((), dtype=torch.long))

    @property
    def target_std(self) -> torch.Tensor:
        return (self.target_sq - self.target_mean**2).clamp_min(1e-4).sqrt()

    @torch.no_grad()
    def update_target_stats(self, targets: torch.Tensor, beta: float) -> None:
        """Fold a batch of value targets into the EMA (μ, E[x²]) with decay `beta` per call (debiased), and
        rescale the output layer so that every V(s) is unchanged (PopArt's "preserving outputs")."""
        mu0, sd0 = self.target_mean.clone(), self.target_std.clone()
        n = int(self.target_updates) + 1
        t = targets.detach().reshape(-1).to(mu0.dtype)
        if n == 1:
            self.target_mean.copy_(t.mean().view(1))
            self.target_sq.copy_((t**2).mean().view(1))
        else:
            # debiased EMA: weight of the new batch is (1-β)/(1-β^n)
            w = (1 - beta) / (1 - beta**n)
            self.target_mean.mul_(1 - w).add_(w * t.mean())
            self.target_sq.mul_(1 - w).add_(w * (t**2).mean())
        self.target_updates.fill_(n)
        mu1, sd1 = self.target_mean, self.target_std
        self.out.weight.mul_(sd0 / sd1)
        self.out.bias.copy_((sd0 * self.out.bias + mu0 - mu1) / sd1)

    def forward(self, piles, pile_mask, knn, field_id, local_idx, local_rel, proprio):
        lead, (piles, mask, knn, fid, lidx, lrel, proprio) = _flatten_obs(
            piles, pile_mask, knn, field_id, local_idx, local_rel, proprio
        )
        if self._shared is None:
            glob, legs = self.encoder(piles, mask, knn, fid, lidx, lrel)
        else:
            with torch.no_grad():
                glob, legs = self._shared[0].encoder(piles, mask, knn, fid, lidx, lrel)
        z = self.trunk(torch.cat([glob, proprio, legs.flatten(-2)], dim=-1))
        v = self.target_mean + self.target_std * self.out(z)
        return v.reshape(*lead, 1)


def init_log_std(cfg: PolicyConfig) -> torch.Tensor:
    """PolicyConfig.init_log_std as an (ACTION_DIM,) tensor (one value is broadcast)."""
    v = torch.as_tensor(cfg.init_log_std, dtype=torch.get_default_dtype()).reshape(-1)
    if v.numel() not in (1, ACTION_DIM):
        raise ValueError(f"init_log_std needs 1 or {ACTION_DIM} values, got {cfg.init_log_std!r}")
    return v.expand(ACTION_DIM).clone()


class _GaussianPolicy(nn.Module):
    """PolicyNet followed by the standalone scale: observation → (loc, scale)."""

    def __init__(self, cfg: PolicyConfig):
        super().__init__()
        self.net = PolicyNet(cfg)
        self.scale = AddStateIndependentNormalScale(ACTION_DIM, scale_lb=cfg.scale_lb)
        with torch.no_grad():
            self.scale.state_independent_scale.copy_(init_log_std(cfg))

    def forward(self, *obs):
        return self.scale(self.net(*obs))


def action_spec() -> Composite:
    return Composite(action=Bounded(-1.0, 1.0, (ACTION_DIM,)))


def make_actor(cfg: PolicyConfig | None = None) -> ProbabilisticActor:
    """The stochastic policy π_θ: writes "loc", "scale", "action" and its log-probability ("action_log_prob").

    In TorchRL's default (RANDOM) exploration mode it samples; under `deterministic()` it returns tanh(μ)."""
    cfg = cfg or PolicyConfig()
    module = TensorDictModule(_GaussianPolicy(cfg), in_keys=list(OBS_KEYS), out_keys=["loc", "scale"])
    return ProbabilisticActor(
        module,
        in_keys=["loc", "scale"],
        spec=action_spec(),
        distribution_class=TanhNormal,
        distribution_kwargs={"low": -1.0, "high": 1.0, "tanh_loc": False},
        return_log_prob=True,
        default_interaction_type=ExplorationType.RANDOM,
    )


def policy_net(actor: ProbabilisticActor) -> PolicyNet:
    """The PolicyNet inside an actor built by `make_actor`."""
    return actor.module[0].module.net


def make_critic(cfg: PolicyConfig | None = None, actor: ProbabilisticActor | None = None) -> ValueOperator:
    """The value network V_φ as a ValueOperator writing "state_value". With `cfg.critic_shares_encoder`, pass the
    actor whose encoder it reads (detached)."""
    cfg = cfg or PolicyConfig()
    shared = None
    if cfg.critic_shares_encoder:
        if actor is None:
            raise ValueError("critic_shares_encoder=True needs the actor")
        shared = policy_net(actor)
    return ValueOperator(ValueNet(cfg, shared), in_keys=list(OBS_KEYS))


def deterministic():
    """Context manager: actors built by `make_actor` output their deterministic action tanh(μ) (evaluation)."""
    return set_exploration_type(ExplorationType.DETERMINISTIC)


def action_distribution_params(actor: ProbabilisticActor, td) -> tuple[torch.Tensor, torch.Tensor]:
    """(loc, scale) of the actor's Gaussian before the tanh for observations `td`, without sampling."""
    out = actor.get_dist_params(td.select(*OBS_KEYS).copy())
    return out["loc"], out["scale"]


WEIGHTS_VERSION_KEY = "__version__"
"""Reserved key of `export_actor_weights`' flat dict: the learner's policy version (0-d int64 array)."""


def export_actor_weights(actor: nn.Module, version: int) -> dict[str, np.ndarray]:
    """The actor's parameters and buffers as a flat {name: numpy array} dict (own memory, native layout), plus
    the version under WEIGHTS_VERSION_KEY. Everything the bus codec can carry; `load_actor_weights` inverts it."""
    out = {k: v.detach().cpu().numpy().copy() for k, v in actor.state_dict().items()}
    out[WEIGHTS_VERSION_KEY] = np.asarray(int(version), dtype=np.int64)
    return out


def enable_field_cache(module: nn.Module, n_fields: int) -> None:
    """Inference processes (actors, evaluation): reuse each field's GAT embeddings across calls while the
    weights stay the same (see FieldEncoder.cache_fields)."""
    for m in module.modules():
        if isinstance(m, FieldEncoder):
            m.cache_fields = n_fields
            m.clear_cache()


def load_actor_weights(actor: nn.Module, weights: dict) -> int:
    """Load a dict made by `export_actor_weights` (numpy arrays or tensors) into `actor` in place (strict: every
    name must match, shapes and floating dtypes included, every float finite). Returns the version. Weights that do not fit raise
    ValueError before anything is copied, so a refused dict never leaves the actor half loaded."""
    state = {k: torch.as_tensor(np.asarray(v)) for k, v in weights.items() if k != WEIGHTS_VERSION_KEY}
    own = actor.state_dict()
    if set(state) != set(own):
        missing, extra = sorted(set(own) - set(state)), sorted(set(state) - set(own))
        raise ValueError(f"weights do not fit the policy: missing {missing[:5]}, unexpected {extra[:5]}")
    for k, t in state.items():
        if t.shape != own[k].shape or t.is_floating_point() != own[k].is_floating_point():
            raise ValueError(f"weights do not fit the policy: {k} is {t.dtype} {tuple(t.shape)}, "
                             f"expected {own[k].dtype} {tuple(own[k].shape)}")
        if t.is_floating_point() and not bool(torch.isfinite(t).all()):
            raise ValueError(f"weights do not fit the policy: {k} is not finite")
    actor.load_state_dict(state, strict=True)
    for m in actor.modules():
        if isinstance(m, FieldEncoder):
            m.clear_cache()
    return int(np.asarray(weights[WEIGHTS_VERSION_KEY])) if WEIGHTS_VERSION_KEY in weights else -1


def load_checkpoint_actor(path) -> ProbabilisticActor:
    """The actor of a PPO checkpoint (a file, or a run / shipped-checkpoint directory), built from the policy
    config stored in it (learner.ppo writes it; common.checkpoint reads it)."""
    from common import checkpoint as ckpt
    from common.config import config_from_dict

    state = ckpt.load(path)
    actor = make_actor(config_from_dict(PolicyConfig, state["config"]["policy"]))
    actor.load_state_dict(state["actor"])
    return actor


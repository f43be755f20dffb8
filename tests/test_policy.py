"""Policy/value networks: GAT equations, invariance to pile order and padding, once-per-field encoding, TorchRL
wrappers, weight export."""

import pytest
import torch
from tensordict import TensorDict

from common.config import PolicyConfig
from common.observation import ACTION_DIM, KNN, PROPRIO_DIM
from common.policy import (
    OBS_KEYS,
    WEIGHTS_VERSION_KEY,
    GATLayer,
    action_distribution_params,
    deterministic,
    export_actor_weights,
    init_log_std,
    load_actor_weights,
    make_actor,
    make_critic,
)
from learner.synthetic import local_view, make_field

CFG = PolicyConfig()


def obs_batch(n_frames=3, n_piles=40, max_piles=48, seed=0, n_fields=1):
    """n_frames observations on n_fields fields (frames cycle through the fields)."""
    gen = torch.Generator().manual_seed(seed)
    fields = [make_field(n_piles, max_piles, gen) for _ in range(n_fields)]
    frames = []
    for t in range(n_frames):
        f = t % n_fields
        idx, rel = local_view(fields[f], 0.5 * (torch.rand(3, 2, generator=gen) * 2 - 1), CFG.n_local)
        frames.append(
            TensorDict(
                {
                    **fields[f],
                    "field_id": torch.tensor([100 + f]),
                    "local_idx": idx,
                    "local_rel": rel,
                    "proprio": torch.randn(PROPRIO_DIM, generator=gen),
                },
                [],
            )
        )
    return torch.stack(frames)


def permute_piles(td, perm):
    """Store pile perm[j] at row j; remap every index into the pile table."""
    inv = torch.empty_like(perm)
    inv[perm] = torch.arange(perm.numel())
    out = td.clone()
    out["piles"] = td["piles"][:, perm]
    out["pile_mask"] = td["pile_mask"][:, perm]
    out["knn"] = inv[td["knn"][:, perm]]
    out["local_idx"] = inv[td["local_idx"]]
    return out


def repad(td, max_piles, garbage=False):
    """The same fields padded to `max_piles` rows (padding rows point at themselves); `garbage` fills padded
    coordinates with random values instead of zeros."""
    n = td.shape[0]
    real = int(td["pile_mask"][0].sum())
    out = td.clone()
    piles = torch.zeros(n, max_piles, 3)
    piles[:, :real] = td["piles"][:, :real]
    if garbage:
        piles[:, real:] = 100 * torch.randn(n, max_piles - real, 3)
        piles[:, -1] = float("nan")
    knn = torch.arange(max_piles).view(1, -1, 1).repeat(n, 1, KNN)
    knn[:, :real] = td["knn"][:, :real]
    mask = torch.zeros(n, max_piles, dtype=torch.bool)
    mask[:, :real] = True
    del out["piles"], out["knn"], out["pile_mask"]
    return TensorDict({**out.to_dict(), "piles": piles, "knn": knn, "pile_mask": mask}, [n])


@pytest.fixture(scope="module")
def actor():
    torch.manual_seed(0)
    a = make_actor(CFG)
    # non-trivial output layers, so that invariance is not tested on a near-constant function
    with torch.no_grad():
        for p in a.parameters():
            if p.dim() == 2 and p.shape[0] in (5, 3):
                p.normal_(0, 0.5)
    return a


@pytest.fixture(scope="module")
def critic():
    torch.manual_seed(1)
    return make_critic(CFG)


def test_gat_layer_matches_naive_equations():
    """Eq. (13)-(15) written out per node and per head, against the vectorised layer."""
    torch.manual_seed(0)
    U, P, F_in, H, D = 2, 12, 3, 4, 8
    layer = GATLayer(F_in, D, H, 0.2)
    h = torch.randn(U, P, F_in)
    nbr = torch.cat([torch.arange(P).view(1, P, 1).expand(U, P, 1), torch.randint(0, P, (U, P, KNN))], -1)
    valid = torch.rand(U, P, 1 + KNN) > 0.2
    valid[..., 0] = True
    gidx = (nbr + P * torch.arange(U).view(U, 1, 1)).reshape(-1)
    out = layer(h, gidx, valid)
    W = layer.lin.weight.view(H, D, F_in)
    ref = torch.zeros(U, P, D)
    for u in range(U):
        for i in range(P):
            acc = torch.zeros(D)
            for k in range(H):
                wh_i = W[k] @ h[u, i]
                js = [nbr[u, i, m] for m in range(1 + KNN) if valid[u, i, m]]
                e = torch.stack(
                    [torch.nn.functional.leaky_relu(layer.att_dst[k] @ wh_i + layer.att_src[k] @ (W[k] @ h[u, j]), 0.2)
                     for j in js]
                )
                alpha = torch.softmax(e, 0)
                acc += sum(a * (W[k] @ h[u, j]) for a, j in zip(alpha, js))
            ref[u, i] = acc / H + layer.bias
    torch.testing.assert_close(out, ref, atol=1e-5, rtol=1e-5)


def test_pile_permutation_leaves_distribution_unchanged(actor, critic):
    td = obs_batch(n_frames=4, n_piles=40, max_piles=48, n_fields=2)
    loc, scale = action_distribution_params(actor, td)
    v = critic(td.clone())["state_value"]
    gen = torch.Generator().manual_seed(3)
    for _ in range(3):
        perm = torch.randperm(48, generator=gen)  # real and padded rows mixed
        tp = permute_piles(td, perm)
        loc2, scale2 = action_distribution_params(actor, tp)
        torch.testing.assert_close(loc2, loc, atol=1e-5, rtol=0)
        torch.testing.assert_close(scale2, scale, atol=1e-5, rtol=0)
        torch.testing.assert_close(critic(tp)["state_value"], v, atol=1e-5, rtol=0)
    assert loc.std() > 1e-3  # the function is not constant


@pytest.mark.parametrize("max_piles,garbage", [(40, False), (64, False), (100, True)])
def test_padding_leaves_distribution_unchanged(actor, critic, max_piles, garbage):
    td = obs_batch(n_frames=3, n_piles=40, max_piles=48, n_fields=3)
    loc, scale = action_distribution_params(actor, td)
    tp = repad(td, max_piles, garbage)
    loc2, scale2 = action_distribution_params(actor, tp)
    torch.testing.assert_close(loc2, loc, atol=1e-5, rtol=0)
    torch.testing.assert_close(scale2, scale, atol=1e-5, rtol=0)
    torch.testing.assert_close(critic(tp)["state_value"], critic(td.clone())["state_value"], atol=1e-5, rtol=0)


def test_batched_encoding_equals_per_frame(actor):
    """Frames of several fields in one batch, with batch dims [2, 3], give what each frame gives alone."""
    td = obs_batch(n_frames=6, n_fields=3)
    loc_b, _ = action_distribution_params(actor, td.reshape(2, 3))
    assert loc_b.shape == (2, 3, ACTION_DIM)
    for t in range(6):
        loc_1, _ = action_distribution_params(actor, td[t])
        torch.testing.assert_close(loc_b.reshape(6, -1)[t], loc_1, atol=1e-5, rtol=0)


def test_gat_runs_once_per_distinct_field(actor):
    net = actor.module[0].module.net
    seen = []
    orig = net.encoder.nodes

    def spy(piles, mask, knn):
        seen.append(piles.shape[0])
        return orig(piles, mask, knn)

    net.encoder.nodes = spy
    try:
        action_distribution_params(actor, obs_batch(n_frames=12, n_fields=3))
    finally:
        net.encoder.nodes = orig
    assert seen == [3]


def test_actor_samples_in_bounds_with_log_prob_and_deterministic_mode(actor):
    td = obs_batch(n_frames=5, n_fields=2)
    out = actor(td.clone())
    a = out["action"]
    assert a.shape == (5, ACTION_DIM) and (a.abs() < 1).all()
    assert torch.isfinite(out["action_log_prob"]).all() and out["action_log_prob"].shape == (5,)
    with deterministic():
        d1 = actor(td.clone())["action"]
        d2 = actor(td.clone())["action"]
    torch.testing.assert_close(d1, d2)
    loc, _ = action_distribution_params(actor, td)
    torch.testing.assert_close(d1, torch.tanh(loc), atol=1e-6, rtol=0)


def test_initial_policy_and_std():
    torch.manual_seed(0)
    a = make_actor(CFG)
    loc, scale = action_distribution_params(a, obs_batch(n_frames=4))
    torch.testing.assert_close(scale, torch.exp(init_log_std(CFG)).expand_as(scale))
    sel = loc[:, 5:]
    torch.testing.assert_close(sel, torch.full_like(sel, CFG.init_selector_loc), atol=0.05, rtol=0)


def test_shared_encoder_critic_owns_no_actor_parameter():
    cfg = PolicyConfig(critic_shares_encoder=True)
    a = make_actor(cfg)
    c = make_critic(cfg, a)
    actor_ids = {id(p) for p in a.parameters()}
    assert not actor_ids & {id(p) for p in c.parameters()}
    v = c(obs_batch(n_frames=2))["state_value"]
    v.sum().backward()
    assert all(p.grad is None for p in a.parameters())


def test_weight_export_roundtrip(actor):
    w = export_actor_weights(actor, version=7)
    assert int(w[WEIGHTS_VERSION_KEY]) == 7
    assert all(hasattr(v, "dtype") and not isinstance(v, torch.Tensor) for v in w.values())
    torch.manual_seed(123)
    other = make_actor(CFG)
    td = obs_batch(n_frames=3)
    assert not torch.allclose(action_distribution_params(other, td)[0], action_distribution_params(actor, td)[0])
    assert load_actor_weights(other, w) == 7
    torch.testing.assert_close(action_distribution_params(other, td)[0], action_distribution_params(actor, td)[0])
    assert set(OBS_KEYS) <= set(td.keys())


def test_value_normalisation_preserves_outputs(critic):
    td = obs_batch(n_frames=4, n_fields=2)
    net = critic.module
    state = {k: v.clone() for k, v in net.state_dict().items()}
    try:
        v0 = critic(td.clone())["state_value"]
        net.update_target_stats(torch.randn(500) * 20 - 40, beta=0.9)
        assert net.target_mean.item() == pytest.approx(-40, abs=3) and net.target_std.item() == pytest.approx(20, abs=3)
        net.update_target_stats(torch.randn(500) * 5 + 3, beta=0.9)
        torch.testing.assert_close(critic(td.clone())["state_value"], v0, atol=1e-4, rtol=1e-5)
    finally:
        net.load_state_dict(state)


def test_field_cache_gives_the_same_actions_and_is_dropped_with_new_weights():
    """The actor-side cache of field embeddings changes no output, and loading weights invalidates it."""
    import torch
    from tensordict import TensorDict

    from actors.mdp import PileMDP
    from common.config import EnvConfig
    from common.policy import (
        action_distribution_params, enable_field_cache, export_actor_weights, load_actor_weights, make_actor,
    )

    mdp = PileMDP(EnvConfig(kind="E2", n_piles=400))
    obs = [mdp.observe(mdp.reset(s)) for s in (1, 2, 1)]
    td = TensorDict({k: torch.from_numpy(__import__("numpy").stack([o[k] for o in obs])) for k in obs[0]}, [3])
    torch.manual_seed(0)
    actor, other = make_actor(), make_actor()
    with torch.no_grad():
        ref = action_distribution_params(actor, td)
        enable_field_cache(actor, 8)
        for _ in range(2):  # the second call is served from the cache
            loc, scale = action_distribution_params(actor, td)
            torch.testing.assert_close(loc, ref[0])
            torch.testing.assert_close(scale, ref[1])
        from common.policy import FieldEncoder

        caches = [m._cache for m in actor.modules() if isinstance(m, FieldEncoder)]
        assert [len(c) for c in caches] == [2]  # two distinct fields among the three frames
        # More fields than the cache holds, in turns: every call is still answered, the cache stays bounded.
        enable_field_cache(actor, 1)
        for _ in range(2):
            torch.testing.assert_close(action_distribution_params(actor, td)[0], ref[0])
        assert [len(c) for c in caches] == [2]  # bounded by what one call needs
        load_actor_weights(actor, export_actor_weights(other, 3))
        torch.testing.assert_close(action_distribution_params(actor, td)[0], action_distribution_params(other, td)[0])


def test_unpadded_groups_give_the_masked_pass_embeddings_and_gradients():
    """Fields of 30, 40 and 48 piles padded to 48 (real piles first, as the MDP lays them out): `nodes` encodes
    each pile count's fields unpadded; embeddings and parameter gradients equal the masked pass over all 48
    nodes, and a layout it cannot take (a hole in the mask) goes the masked way."""
    from common.policy import FieldEncoder

    torch.manual_seed(0)
    enc = FieldEncoder(CFG)
    gen = torch.Generator().manual_seed(1)
    fields = [make_field(n, 48, gen) for n in (40, 30, 48, 40)]
    piles, mask, knn = (torch.stack([f[k] for f in fields]) for k in ("piles", "pile_mask", "knn"))

    def run(fn):
        enc.zero_grad()
        h = fn(piles, mask, knn)
        (h * torch.linspace(-1, 1, h.numel()).view_as(h)).sum().backward()
        return h.detach(), [p.grad.clone() for p in enc.layers.parameters()]

    h_groups, g_groups = run(enc.nodes)
    h_masked, g_masked = run(enc._nodes)
    torch.testing.assert_close(h_groups, h_masked, atol=1e-6, rtol=0)
    for a, b in zip(g_groups, g_masked):
        torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-5)
    assert (h_groups[1, 30:] == 0).all() and (h_groups[1, :30] != 0).any()

    calls = []
    orig = enc._nodes
    enc._nodes = lambda p, m, k: calls.append(m is None) or orig(p, m, k)
    try:
        enc.nodes(piles, mask, knn)
        holed = mask.clone()
        holed[0, 5] = False
        enc.nodes(piles, holed, knn)
    finally:
        del enc._nodes
    assert calls == [True, True, True, False]  # three unpadded groups, then one masked pass

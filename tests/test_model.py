"""The shared model (common/): sizes, the GRU and RSSM formulas, the actor, the edge's policy_step."""
import math

import numpy as np
import pytest
import torch

from selfdreamer.common.config import load_config
from selfdreamer.common.dists import TanhNormal, diag_gaussian_kl, gaussian_std
from selfdreamer.common.encoder import ConvEncoder, preprocess_image
from selfdreamer.common.heads import MLP, ActorHead
from selfdreamer.common.policy import Policy, policy_step
from selfdreamer.common.rssm import RSSM, LayerNormGRUCell


def test_paper_sizes_follow_the_reference():
    cfg = load_config("paper")
    with torch.device("meta"):
        policy = Policy(cfg.model, 6)
    assert policy.encoder.out_dim == 1536                                   # 2 * 2 * 384
    assert [c.out_channels for c in policy.encoder.convs] == [48, 96, 192, 384]
    assert all(c.kernel_size == (4, 4) and c.stride == (2, 2) and c.padding == (0, 0)
               for c in policy.encoder.convs)
    r = policy.rssm
    assert (r.deter, r.hidden, r.stoch, r.feat_dim) == (200, 200, 32, 232)
    assert r.gru.layer.in_features == 200 + 200 and r.gru.layer.out_features == 600
    assert r.obs_out.in_features == 200 + 1536 and r.obs_dist.out_features == 64
    assert r.gru.norm.eps == 1e-3 and r.gru.norm.normalized_shape == (600,)
    assert len(policy.actor.hidden) == 4 and policy.actor.hidden[0].out_features == 400


def test_encoder_output_and_preprocessing():
    enc = ConvEncoder(depth=4, kernels=(4, 4, 4, 4))
    img = torch.randint(0, 256, (2, 3, 64, 64, 3), dtype=torch.uint8)
    x = preprocess_image(img)
    assert x.shape == (2, 3, 3, 64, 64)
    assert torch.equal(x[0, 1, 2, 5, 7], img[0, 1, 5, 7, 2].float() / 255 - 0.5)
    assert enc(x).shape == (2, 3, 4 * 8 * 2 * 2)
    with pytest.raises(TypeError, match="uint8"):
        preprocess_image(img.float())


def test_keras_init_glorot_uniform_and_zero_bias():
    mlp = MLP(300, 1, 2, 500)
    w = mlp.hidden[0].weight
    bound = math.sqrt(6 / (300 + 500))
    assert w.abs().max() <= bound and w.abs().max() > 0.9 * bound
    assert torch.count_nonzero(mlp.hidden[0].bias) == 0


def test_layer_norm_gru_matches_the_formula():
    torch.manual_seed(0)
    cell = LayerNormGRUCell(5, 3)
    with torch.no_grad():
        cell.norm.weight.uniform_(0.5, 1.5)
        cell.norm.bias.uniform_(-0.5, 0.5)
    x, h = torch.randn(2, 5), torch.randn(2, 3)
    W, b = cell.layer.weight.detach().numpy(), cell.layer.bias.detach().numpy()
    parts = np.concatenate([x.numpy(), h.numpy()], -1) @ W.T + b
    mu, var = parts.mean(-1, keepdims=True), parts.var(-1, keepdims=True)
    parts = (parts - mu) / np.sqrt(var + 1e-3) * cell.norm.weight.detach().numpy() + cell.norm.bias.detach().numpy()
    reset, cand, update = np.split(parts, 3, -1)
    sig = lambda v: 1 / (1 + np.exp(-v))
    c = np.tanh(sig(reset) * cand)
    u = sig(update - 1)
    want = u * c + (1 - u) * h.numpy()
    np.testing.assert_allclose(cell(x, h).detach().numpy(), want, rtol=1e-5, atol=1e-6)


def test_gaussian_std_and_kl():
    raw = torch.tensor([-100.0, 0.0, 100.0])
    np.testing.assert_allclose(gaussian_std(raw, 0.1).numpy(), [0.1, 1.1, 2.1], atol=1e-6)
    m1, s1, m2, s2 = torch.tensor([[0.3, -1.0]]), torch.tensor([[0.5, 2.0]]), torch.tensor([[1.0, 0.0]]), torch.tensor([[1.5, 0.7]])
    want = sum(math.log(b / a) + (a * a + (x - y) ** 2) / (2 * b * b) - 0.5
               for x, a, y, b in zip([0.3, -1.0], [0.5, 2.0], [1.0, 0.0], [1.5, 0.7]))
    assert diag_gaussian_kl(m1, s1, m2, s2).item() == pytest.approx(want, rel=1e-5)


def test_observe_resets_state_and_action_where_is_first():
    torch.manual_seed(0)
    rssm = RSSM(embed_dim=6, action_dim=2, deter=5, hidden=7, stoch=3)
    B, T = 3, 6
    embed, action = torch.randn(B, T, 6), torch.randn(B, T, 2)
    is_first = torch.zeros(B, T, dtype=torch.bool)
    is_first[:, 0] = True
    is_first[:, 3] = True          # an episode boundary inside every sequence
    post, prior = rssm.observe(embed, action, is_first)
    assert post.deter.shape == (B, T, 5) and prior.mean.shape == (B, T, 3) and post.stoch.shape == (B, T, 3)
    # h right after a reset depends on nothing before it: GRU(act(img_in([0, 0])), 0)
    fresh = rssm.img_step(rssm.initial(1), torch.zeros(1, 2)).deter[0]
    for b in range(B):
        for t in (0, 3):
            torch.testing.assert_close(post.deter[b, t], fresh)
    # the prior shares the posterior's h and is a function of it
    torch.testing.assert_close(prior.mean, rssm.prior_stats(post.deter)[0])
    assert torch.all(post.std > rssm.min_std) and torch.all(prior.std > rssm.min_std)


def test_observe_equals_stepwise_obs_step():
    torch.manual_seed(0)
    rssm = RSSM(embed_dim=6, action_dim=2, deter=5, hidden=7, stoch=3)
    embed, action = torch.randn(2, 4, 6), torch.randn(2, 4, 2)
    is_first = torch.zeros(2, 4, dtype=torch.bool)
    torch.manual_seed(1)
    post, _ = rssm.observe(embed, action, is_first)
    torch.manual_seed(1)
    state = rssm.initial(2)
    for t in range(4):
        state = rssm.obs_step(state, action[:, t], embed[:, t])
        torch.testing.assert_close(state.deter, post.deter[:, t])
        torch.testing.assert_close(state.stoch, post.stoch[:, t])


def test_tpc_posterior_reads_only_the_embedding_and_uses_the_prior_std():
    torch.manual_seed(0)
    rssm = RSSM(embed_dim=6, action_dim=2, deter=5, hidden=7, stoch=3, posterior="embed")
    embed, action = torch.randn(2, 4, 6), torch.randn(2, 4, 2)
    post, prior = rssm.observe(embed, action, torch.zeros(2, 4, dtype=torch.bool))
    torch.testing.assert_close(post.std, prior.std)
    assert not post.std.requires_grad or post.std.grad_fn is None
    want = rssm.obs_dist(torch.nn.functional.elu(rssm.obs_out(embed)))
    torch.testing.assert_close(post.mean, want)
    assert "img_dist" in rssm.edge_modules()


def test_actor_tanh_normal():
    torch.manual_seed(0)
    actor = ActorHead(8, 3, layers=2, units=16, min_std=0.1, mean_scale=5.0, mode_samples=50)
    big = actor(torch.randn(4, 8) * 100)
    assert torch.all(big.mean.abs() <= 5.0) and torch.all(big.std >= 0.1)
    assert torch.all(big.rsample().abs() <= 1)
    dist = actor(torch.randn(4, 8))
    a = dist.rsample()
    assert a.shape == (4, 3) and torch.all(a.abs() < 1)
    # log-prob of a sample evaluated through atanh agrees with the pre-tanh evaluation
    x = dist._pre(None)
    torch.testing.assert_close(dist.log_prob(torch.tanh(x)), dist._log_prob_pre(x), rtol=1e-3, atol=1e-3)
    # mode = the best of n samples by log-prob
    d = TanhNormal(torch.tensor([[0.3, -0.2]]), torch.tensor([[0.05, 0.05]]))
    torch.manual_seed(3)
    mode = d.mode(64)
    torch.manual_seed(3)
    xs = d._pre(64)
    best = torch.tanh(xs[d._log_prob_pre(xs).argmax(0)[0], 0])
    torch.testing.assert_close(mode[0], best)
    ent = d.entropy(4000)
    # entropy of tanh(N) = H(N) + E[log |dtanh/dx|]; for small std, approx H(N) + log(1 - tanh^2(mu))
    approx = sum(0.5 * math.log(2 * math.pi * math.e * 0.05 ** 2) + math.log(1 - math.tanh(m) ** 2)
                 for m in (0.3, -0.2))
    assert ent.item() == pytest.approx(approx, abs=0.02)


def test_policy_step_resets_carry_and_uses_mode_for_eval():
    cfg = load_config("debug")
    torch.manual_seed(0)
    policy = Policy(cfg.model, 2)
    obs = np.random.default_rng(0).integers(0, 255, (2, 64, 64, 3), dtype=np.uint8)
    carry, a = policy_step(policy, None, obs, np.array([True, True]), sample=True)
    assert a.shape == (2, 2) and a.dtype == np.float32 and np.all(np.abs(a) <= 1)
    carry, _ = policy_step(policy, carry, obs, np.array([False, False]), sample=True)
    # env 0 starts a new episode: its output must equal a fresh start's, env 1 keeps its history
    torch.manual_seed(5)
    c_reset, a_reset = policy_step(policy, carry, obs, np.array([True, False]), sample=False)
    torch.manual_seed(5)
    c_fresh, a_fresh = policy_step(policy, policy.initial(2), obs, np.array([True, True]), sample=False)
    torch.testing.assert_close(c_reset.state.deter[0], c_fresh.state.deter[0])
    assert not torch.allclose(c_reset.state.deter[1], c_fresh.state.deter[1])
    np.testing.assert_allclose(a_reset[0], a_fresh[0])
    with pytest.raises(ValueError, match="obs"):
        policy_step(policy, None, obs[..., :2], np.array([True, True]), sample=True)
    with pytest.raises(ValueError, match="is_first"):
        policy_step(policy, None, obs, np.array([True]), sample=True)


def test_entropy_estimator_equals_full_log_prob_on_the_same_samples():
    torch.manual_seed(0)
    mean, std = torch.randn(5, 3, requires_grad=True), (torch.rand(5, 3) + 0.2).requires_grad_()
    dist = TanhNormal(mean, std)
    torch.manual_seed(1)
    fast = dist.entropy(50)
    torch.manual_seed(1)
    full = -dist._log_prob_pre(dist._pre(50)).mean(0)            # the reference's SampleDist.entropy
    torch.testing.assert_close(fast, full)
    g_fast = torch.autograd.grad(fast.sum(), [mean, std])
    g_full = torch.autograd.grad(full.sum(), [mean, std])
    for a, b in zip(g_fast, g_full):
        torch.testing.assert_close(a, b)

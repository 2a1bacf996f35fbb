"""DreamerPro's losses, KL balancing, TPC, lambda-returns, augmentation and the optimiser vs hand computations."""
import math

import numpy as np
import pytest
import torch

from selfdreamer.cloud.learn.augment import random_shift
from selfdreamer.cloud.learn.behavior import lambda_return
from selfdreamer.cloud.learn.losses import PrototypeHead, kl_balance, proto_losses, sinkhorn, tpc_losses
from selfdreamer.cloud.learn.optim import Optimizer
from selfdreamer.common.rssm import State


def _np_sinkhorn(scores, eps, iters):
    """The plain (not log-space) algorithm in the reference's K x N layout."""
    Q = np.exp(scores.T.astype(np.float64) / eps)
    Q /= Q.sum()
    K, N = Q.shape
    for _ in range(iters):
        Q /= Q.sum(1, keepdims=True) * K
        Q /= Q.sum(0, keepdims=True) * N
    return (Q * N).T


def test_sinkhorn_matches_plain_algorithm_and_marginals():
    torch.manual_seed(0)
    N, K = 12, 5
    scores = torch.randn(N, K) * 0.3
    q = sinkhorn(scores, eps=0.05, iters=3)
    np.testing.assert_allclose(q.numpy(), _np_sinkhorn(scores.numpy(), 0.05, 3), rtol=1e-4, atol=1e-6)
    # before the N scaling: each sample's column sums to exactly 1/N after the last step ...
    np.testing.assert_allclose((q / N).sum(1).numpy(), np.full(N, 1 / N), rtol=1e-5)
    # ... and each prototype's row converges to 1/K
    q_many = sinkhorn(scores, eps=0.05, iters=200)
    np.testing.assert_allclose((q_many / N).sum(0).numpy(), np.full(K, 1 / K), rtol=1e-3)
    assert not q.requires_grad
    # log-space is stable where the plain algorithm would overflow (eps = 0.0125, large scores)
    big = sinkhorn(torch.randn(N, K) * 50, eps=0.0125, iters=3)
    assert torch.isfinite(big).all()


def _np_log_softmax(x):
    x = x - x.max(-1, keepdims=True)
    return x - np.log(np.exp(x).sum(-1, keepdims=True))


def test_proto_losses_match_hand_computation():
    torch.manual_seed(0)
    B, T, E, F, K, D, w = 2, 4, 6, 5, 7, 3, 1
    head = PrototypeHead(E, F, K, D)
    head.normalize_prototypes_()
    np.testing.assert_allclose(head.prototypes.norm(dim=1).detach().numpy(), np.ones(K), rtol=1e-6)
    embed, feat, ema = torch.randn(2 * B, T, E), torch.randn(2 * B, T, F), torch.randn(2 * B, T, E)
    target = head.target(ema)
    out = proto_losses(head, embed, feat, target, temperature=0.1, sinkhorn_eps=0.05, sinkhorn_iters=3,
                       warm_up=w)
    C = head.prototypes.detach().numpy().astype(np.float64)
    lin = lambda layer, x: x @ layer.weight.detach().numpy().T + layer.bias.detach().numpy()
    z_raw, y_raw = lin(head.obs_proj, embed.numpy()), lin(head.feat_proj, feat.numpy())
    zt = lin(head.ema_obs_proj, ema.numpy())
    nz = lambda x: x / np.linalg.norm(x, axis=-1, keepdims=True)
    z, y, zt = nz(z_raw), nz(y_raw), nz(zt)
    lp_z = _np_log_softmax(z[:, w:] @ C.T / 0.1)
    lp_y = _np_log_softmax(y[:, w:] @ C.T / 0.1)
    s = zt[:, w:] @ C.T
    q1 = _np_sinkhorn(s[:B].reshape(-1, K), 0.05, 3).reshape(B, T - w, K)
    q2 = _np_sinkhorn(s[B:].reshape(-1, K), 0.05, 3).reshape(B, T - w, K)
    swav = -0.5 * (q2 * lp_z[:B]).sum(-1).mean() - 0.5 * (q1 * lp_z[B:]).sum(-1).mean()
    temp = -(np.concatenate([q1, q2]) * lp_y).sum(-1).mean()
    norm = ((np.linalg.norm(z_raw, axis=-1) - 1) ** 2).mean() + ((np.linalg.norm(y_raw, axis=-1) - 1) ** 2).mean()
    assert out["swav"].item() == pytest.approx(swav, rel=1e-4)
    assert out["temp"].item() == pytest.approx(temp, rel=1e-4)
    assert out["norm"].item() == pytest.approx(norm, rel=1e-4)
    # the EMA branch carries no gradient; the online projections and prototypes do
    g = torch.autograd.grad(out["swav"] + out["temp"], [head.prototypes, head.obs_proj.weight, head.feat_proj.weight])
    assert all(x.abs().sum() > 0 for x in g)
    assert not target.requires_grad and not head.ema_obs_proj.weight.requires_grad


def _gauss(mean, std):
    return State(mean, std, mean, torch.zeros(mean.shape[:-1] + (1,)))


@pytest.mark.parametrize("free", [0.0, 1.0, 100.0])
def test_kl_balancing_value_and_routing(free):
    torch.manual_seed(0)
    qm, qs = torch.randn(3, 4, 2, requires_grad=True), (torch.rand(3, 4, 2) + 0.5).requires_grad_()
    pm, ps = torch.randn(3, 4, 2, requires_grad=True), (torch.rand(3, 4, 2) + 0.5).requires_grad_()
    loss, value = kl_balance(_gauss(qm, qs), _gauss(pm, ps), balance=0.8, free=free, free_avg=True)
    kl = (np.log(ps.detach().numpy() / qs.detach().numpy())
          + (qs.detach().numpy() ** 2 + (qm.detach().numpy() - pm.detach().numpy()) ** 2)
          / (2 * ps.detach().numpy() ** 2) - 0.5).sum(-1)
    want = 0.2 * max(kl.mean(), free) + 0.8 * max(kl.mean(), free)
    assert loss.item() == pytest.approx(want, rel=1e-5)
    np.testing.assert_allclose(value.numpy(), kl, rtol=1e-5)
    gq = torch.autograd.grad(loss, [qm], retain_graph=True)[0]
    gp = torch.autograd.grad(loss, [pm])[0]
    if free > kl.mean():
        assert gq.abs().sum() == 0 and gp.abs().sum() == 0            # both clamped: no gradient
    else:
        # d/dq of 0.2 KL(q || sg p) and d/dp of 0.8 KL(sg q || p): mean gradient is -(d/dp)/0.8*0.2
        n = kl.size
        dq = 0.2 * (qm - pm).detach() / ps.detach() ** 2 / n
        torch.testing.assert_close(gq, dq)
        torch.testing.assert_close(gp, -dq / 0.2 * 0.8)


def test_kl_free_nats_per_step_when_not_averaged():
    qm, qs = torch.zeros(1, 2, 1), torch.ones(1, 2, 1)
    pm, ps = torch.tensor([[[0.1], [3.0]]]), torch.ones(1, 2, 1)
    loss, _ = kl_balance(_gauss(qm, qs), _gauss(pm, ps), balance=0.8, free=1.0, free_avg=False)
    assert loss.item() == pytest.approx((1.0 + 4.5) / 2, rel=1e-6)    # max(0.005, 1), max(4.5, 1)


def test_lambda_return_matches_hand_loop():
    rng = np.random.default_rng(0)
    H, N, gamma, lam = 6, 3, 0.99, 0.95
    r, v, boot = rng.normal(size=(H, N)), rng.normal(size=(H, N)), rng.normal(size=N)
    want = np.zeros((H, N))
    for n in range(N):
        nxt = boot[n]
        for t in reversed(range(H)):
            v_next = v[t + 1, n] if t + 1 < H else boot[n]
            want[t, n] = r[t, n] + gamma * ((1 - lam) * v_next + lam * nxt)
            nxt = want[t, n]
    got = lambda_return(torch.tensor(r), torch.tensor(v), torch.full((H, N), gamma, dtype=torch.float64), torch.tensor(boot), lam)
    np.testing.assert_allclose(got.numpy(), want, rtol=1e-10)
    # last step: R = r + gamma * bootstrap
    np.testing.assert_allclose(got[-1].numpy(), r[-1] + gamma * boot, rtol=1e-10)


def test_tpc_losses_match_hand_computation():
    torch.manual_seed(0)
    B, T, D, w = 3, 3, 2, 1
    e, pm, ps = torch.randn(B, T, D), torch.randn(B, T, D), torch.rand(B, T, D) + 0.5
    torch.manual_seed(1)
    out = tpc_losses(e, pm, ps, perturb_std=0.2, warm_up=w)
    torch.manual_seed(1)
    et = (e + 0.2 * torch.randn_like(e)).numpy().astype(np.float64)
    e, pm, ps = (x.numpy().astype(np.float64) for x in (e, pm, ps))
    logn = lambda x, m, s: (-0.5 * ((x - m) / s) ** 2 - np.log(s) - 0.5 * math.log(2 * math.pi)).sum(-1)
    tpc, spc = [], []
    for t in range(T):
        for i in range(B):
            lt = np.array([logn(et[i, t], pm[j, t], ps[j, t]) for j in range(B)])
            ls = np.array([logn(et[i, t], e[j, t], 0.2) for j in range(B)])
            if t >= w:
                tpc.append(-(lt[i] - np.log(np.exp(lt).sum())))
            spc.append(-(ls[i] - np.log(np.exp(ls).sum())))
    csc = -np.mean([logn(e[b, t], pm[b, t], ps[b, t]) for b in range(B) for t in range(w, T)])
    assert out["tpc"].item() == pytest.approx(np.mean(tpc), rel=1e-4)
    assert out["spc"].item() == pytest.approx(np.mean(spc), rel=1e-4)
    assert out["csc"].item() == pytest.approx(csc, rel=1e-4)


def test_random_shift_integer_shift_replicates_edges():
    img = torch.arange(2 * 2 * 1 * 6 * 6, dtype=torch.float32).reshape(2, 2, 1, 6, 6)
    out = random_shift(img, 3.0, delta=torch.tensor([[2.0, 0.0], [0.0, -1.0]]))
    # sequence 0 moved right by 2 (left edge column replicated), the same for both frames
    want0 = torch.cat([img[0, :, :, :, :1].expand(2, 1, 6, 2), img[0, :, :, :, :4]], -1)
    torch.testing.assert_close(out[0], want0)
    # sequence 1 moved up by 1 (bottom row replicated)
    want1 = torch.cat([img[1, :, :, 1:, :], img[1, :, :, -1:, :]], -2)
    torch.testing.assert_close(out[1], want1)
    torch.testing.assert_close(random_shift(img, 3.0, delta=torch.zeros(2, 2)), img)
    torch.manual_seed(0)
    shifted = random_shift(torch.rand(4, 3, 3, 8, 8), 3.0)
    assert shifted.shape == (4, 3, 3, 8, 8)


def test_optimizer_is_keras_adam_with_clip_and_multiplicative_decay():
    p = torch.nn.Parameter(torch.tensor([1.0, -2.0]))
    opt = Optimizer("t", [p], lr=0.1, eps=1e-5, clip=1.0, weight_decay=0.01)
    p.grad = torch.tensor([3.0, 4.0])                       # norm 5 -> clipped to 1
    norm = opt.step()
    assert norm.item() == pytest.approx(5.0)
    g = np.array([0.6, 0.8])
    m, v = 0.1 * g, 0.001 * g * g
    lr_t = 0.1 * math.sqrt(1 - 0.999) / (1 - 0.9)
    want = np.array([1.0, -2.0]) * 0.99 - lr_t * m / (np.sqrt(v) + 1e-5)
    np.testing.assert_allclose(p.detach().numpy(), want, rtol=1e-6)
    state = opt.state_dict()
    assert state["state"][0]["step"] == 1

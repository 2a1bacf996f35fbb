"""SelfDreamer's ACT (Eqs. 3-6): values vs numpy loops and the gradient routing of every term."""
import numpy as np
import pytest
import torch

from selfdreamer.cloud.learn import Learner
from selfdreamer.cloud.learn.losses.act import act_losses, transition_pairs
from selfdreamer.common.config import load_config
from selfdreamer.common.encoder import preprocess_image


def _cos(u, v):
    return float(np.dot(u, v) / (np.linalg.norm(u) * np.linalg.norm(v)))


def _hand(cA, cT, action, deter, is_first):
    """Eqs. 3-6 with explicit loops; every sum divided by its number of terms."""
    k = len(cA)
    pairs = [(action[b, i + 1], deter[b, i + 1] - deter[b, i])
             for b in range(action.shape[0]) for i in range(action.shape[1] - 1) if not is_first[b, i + 1]]
    N = len(pairs)
    D = lambda u, v: 1.0 - _cos(u, v)
    assign = [min(range(k), key=lambda i: D(a, cA[i])) for a, _ in pairs]          # Eq. 3
    pull = sum(D(cA[assign[p]], a) for p, (a, _) in enumerate(pairs)) / N
    push = sum(D(cA[i], cA[j]) for i in range(k) for j in range(i + 1, k)) / (k * (k - 1) / 2)
    first = sum(_cos(cA[i], a) * D(cT[i], t) for i in range(k) for a, t in pairs) / (k * N)
    second = sum(D(cT[assign[p]], t) for p, (_, t) in enumerate(pairs)) / N       # Eq. 5 sets
    return {"act_action": pull - push, "act_transition": first + second, "act_pull": pull,
            "act_push": push, "act_t_proto": first, "act_t_model": second}


def test_act_losses_equal_hand_computation():
    rng = np.random.default_rng(0)
    B, T, n, m, k = 3, 5, 2, 4, 3
    action = rng.uniform(-1, 1, (B, T, n)).astype(np.float32)
    deter = rng.normal(size=(B, T, m)).astype(np.float32)
    is_first = np.zeros((B, T), bool)
    is_first[:, 0] = True
    is_first[1, 3] = True                                  # an episode start mid-sequence
    action[is_first] = 0.0
    cA, cT = rng.normal(size=(k, n)).astype(np.float32), rng.normal(size=(k, m)).astype(np.float32)
    got = act_losses(torch.tensor(cA), torch.tensor(cT),
                     *transition_pairs(torch.tensor(action), torch.tensor(deter), torch.tensor(is_first)))
    want = _hand(cA, cT, action, deter, is_first)
    for key, value in want.items():
        assert got[key].item() == pytest.approx(value, rel=1e-5, abs=1e-6), key
    _, _, mask = transition_pairs(torch.tensor(action), torch.tensor(deter), torch.tensor(is_first))
    assert mask.sum().item() == B * (T - 1) - 1            # only the pair into the boundary is dropped


def test_transition_pairs_layout():
    action = torch.arange(2 * 3 * 1, dtype=torch.float32).reshape(2, 3, 1)
    deter = torch.arange(2 * 3 * 2, dtype=torch.float32).reshape(2, 3, 2) ** 2
    a, t, mask = transition_pairs(action, deter, torch.zeros(2, 3, dtype=torch.bool))
    # pair (b=0, i=0): the action that led to step 1, and h_1 - h_0
    assert a[0].item() == action[0, 1, 0].item()
    torch.testing.assert_close(t[0], deter[0, 1] - deter[0, 0])
    torch.testing.assert_close(t[3], deter[1, 2] - deter[1, 1])
    assert a.shape == (4, 1) and t.shape == (4, 2) and mask.tolist() == [1.0] * 4


def test_act_gradient_routing_at_the_loss():
    torch.manual_seed(0)
    cA = torch.randn(4, 2, requires_grad=True)
    cT = torch.randn(4, 3, requires_grad=True)
    world = torch.randn(6, 3, requires_grad=True)           # stands in for the world model
    actions = torch.randn(6, 2, requires_grad=True)         # data: must get nothing
    transitions = world * 2.0
    out = act_losses(cA, cT, actions, transitions, torch.ones(6))

    def grads(term):
        return dict(zip(["cA", "cT", "world", "actions"],
                        torch.autograd.grad(out[term], [cA, cT, world, actions], retain_graph=True,
                                            allow_unused=True)))

    g = grads("act_action")
    assert g["cA"].abs().sum() > 0 and g["cT"] is None and g["world"] is None
    assert g["actions"] is None or g["actions"].abs().sum() == 0
    g = grads("act_t_proto")
    assert g["cT"].abs().sum() > 0 and g["cA"] is None and g["world"] is None and g["actions"] is None
    g = grads("act_t_model")
    assert g["world"].abs().sum() > 0 and g["cA"] is None and g["cT"] is None and g["actions"] is None


def _batch(cfg, A, seed=0):
    rng = np.random.default_rng(seed)
    B, T = cfg.train.batch, cfg.train.length
    first = np.zeros((B, T), bool)
    first[:, 0] = True
    return {"image": torch.from_numpy(rng.integers(0, 255, (B, T, 64, 64, 3), dtype=np.uint8)),
            "action": torch.from_numpy(rng.uniform(-1, 1, (B, T, A)).astype(np.float32)),
            "is_first": torch.from_numpy(first)}


def test_act_gradient_routing_through_the_real_world_model():
    cfg = load_config("debug")
    learner = Learner.of(cfg, 2, "cpu", seed=0)
    data = _batch(cfg, 2)
    policy = learner.policy
    embed = policy.encoder(preprocess_image(data["image"]))
    post, _ = policy.rssm.observe(embed, data["action"], data["is_first"])
    out = act_losses(learner.act.action, learner.act.transition,
                     *transition_pairs(data["action"], post.deter, data["is_first"]))
    named = {f"{m}.{n}": p for m, mod in learner.modules.items() for n, p in mod.named_parameters()
             if p.requires_grad}

    def receiving(term):
        gs = torch.autograd.grad(out[term], list(named.values()), retain_graph=True, allow_unused=True)
        return {n for n, g in zip(named, gs) if g is not None and g.abs().sum() > 0}

    assert receiving("act_action") == {"act.action"}
    assert receiving("act_t_proto") == {"act.transition"}
    world = receiving("act_t_model")
    assert not any(n.startswith(("act.", "proto.", "reward_head.", "critic.", "policy.actor.")) for n in world), world
    for must in ("policy.encoder.convs.0.weight", "policy.rssm.gru.layer.weight", "policy.rssm.img_in.weight",
                 "policy.rssm.obs_out.weight", "policy.rssm.obs_dist.weight"):
        assert must in world, must
    assert not any(n.startswith(("policy.rssm.img_out", "policy.rssm.img_dist")) for n in world)  # prior head is off h's path


def test_sum_reduction_is_the_mean_times_each_terms_count():
    """agent.act.reduction=sum: the paper's literal sums of Eqs. 4 and 6, term by term."""
    rng = np.random.default_rng(1)
    B, T, n, m, k = 3, 6, 2, 5, 4
    action = torch.tensor(rng.uniform(-1, 1, (B, T, n)).astype(np.float32))
    deter = torch.tensor(rng.normal(size=(B, T, m)).astype(np.float32))
    is_first = torch.zeros(B, T, dtype=torch.bool)
    is_first[:, 0] = True
    is_first[2, 4] = True
    cA, cT = torch.tensor(rng.normal(size=(k, n))), torch.tensor(rng.normal(size=(k, m)))
    pairs = transition_pairs(action, deter, is_first)
    mean = act_losses(cA, cT, *pairs)
    total = act_losses(cA, cT, *pairs, reduction="sum")
    N = B * (T - 1) - 1
    counts = {"act_pull": N, "act_push": k * (k - 1) / 2, "act_t_proto": k * N, "act_t_model": N}
    for key, count in counts.items():
        assert total[key].item() == pytest.approx(mean[key].item() * count, rel=1e-5), key
    assert total["act_action"].item() == pytest.approx(total["act_pull"].item() - total["act_push"].item(), rel=1e-6)
    assert total["act_transition"].item() == pytest.approx(
        total["act_t_proto"].item() + total["act_t_model"].item(), rel=1e-6)
    hand = _hand(cA.numpy(), cT.numpy(), action.numpy(), deter.numpy(), is_first.numpy())
    assert total["act_t_model"].item() == pytest.approx(hand["act_t_model"] * N, rel=1e-5)
    with pytest.raises(ValueError, match="agent.act.reduction"):
        act_losses(cA, cT, *pairs, reduction="avg")


def test_the_learner_uses_the_configured_reduction():
    out = {}
    for reduction in ("mean", "sum"):
        cfg = load_config("debug", overrides=[f"agent.act.reduction={reduction}"])
        learner = Learner.of(cfg, 2, "cpu", seed=0)
        batch = _batch(cfg, 2)
        batch["reward"] = torch.zeros(cfg.train.batch, cfg.train.length)
        out[reduction] = learner.update(batch)
    N = 2 * cfg.train.batch * (cfg.train.length - 1 - cfg.agent.proto.warm_up)   # both views' pairs, no warm-up
    assert out["sum"]["act_t_model"] == pytest.approx(out["mean"]["act_t_model"] * N, rel=1e-4)
    assert out["sum"]["kl_loss"] == pytest.approx(out["mean"]["kl_loss"], rel=1e-5)   # the same first update

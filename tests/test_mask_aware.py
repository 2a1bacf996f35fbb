"""agent.mask_aware: at a masked step the RSSM's posterior is its prior (issue 11, part 3 option)."""
import numpy as np
import pytest
import torch

from selfdreamer.cloud.learn import Learner
from selfdreamer.common.config import load_config
from selfdreamer.common.rssm import RSSM
from selfdreamer.protocol.masking import is_kept

B, T, E, A = 3, 7, 10, 2


def _inputs(seed=0):
    g = torch.Generator().manual_seed(seed)
    embed = torch.randn(B, T, E, generator=g)
    action = torch.rand(B, T, A, generator=g) * 2 - 1
    is_first = torch.zeros(B, T, dtype=torch.bool)
    is_first[:, 0] = True
    kept = torch.from_numpy(is_kept(np.arange(T) + np.array([[0], [1], [2]]), 3))   # windows at 3 offsets
    return embed, action, is_first, kept


def _observe(rssm, *args, seed=0, **kw):
    torch.manual_seed(seed)
    return rssm.observe(*args, **kw)


def test_the_posterior_at_a_masked_step_is_the_prior():
    torch.manual_seed(0)
    rssm = RSSM(E, A, deter=8, hidden=8, stoch=4)
    embed, action, is_first, kept = _inputs()
    assert kept.any() and (~kept).any()
    post, prior = _observe(rssm, embed, action, is_first, kept=kept)
    masked = ~kept
    for field in ("mean", "std", "stoch", "deter"):
        assert torch.equal(getattr(post, field)[masked], getattr(prior, field)[masked]), field
    p_mean, p_std = rssm.prior_stats(post.deter)                     # what the prior head says there
    torch.testing.assert_close(post.mean[masked], p_mean[masked])
    torch.testing.assert_close(post.std[masked], p_std[masked])
    assert not torch.allclose(post.mean[kept], prior.mean[kept])     # kept steps still observe
    # the padded frame's embedding changes nothing, at that step or later
    changed = embed.clone()
    changed[masked] += 5.0
    again, _ = _observe(rssm, changed, action, is_first, kept=kept)
    for x, y in zip(post, again):
        assert torch.equal(x, y)


def test_without_kept_or_with_every_step_kept_nothing_changes():
    torch.manual_seed(0)
    rssm = RSSM(E, A, deter=8, hidden=8, stoch=4)
    embed, action, is_first, _ = _inputs()
    base = _observe(rssm, embed, action, is_first)
    every = _observe(rssm, embed, action, is_first, kept=torch.ones(B, T, dtype=torch.bool))
    for a, b in zip(base, every):
        for x, y in zip(a, b):
            assert torch.equal(x, y)


def _batch(cfg, seed=0, kept=True):
    rng = np.random.default_rng(seed)
    Bt, Tt = cfg.train.batch, cfg.train.length
    first = np.zeros((Bt, Tt), bool)
    first[:, 0] = True
    batch = {"image": rng.integers(0, 255, (Bt, Tt, 64, 64, 3), dtype=np.uint8),
             "action": rng.uniform(-1, 1, (Bt, Tt, 2)).astype(np.float32),
             "reward": rng.normal(size=(Bt, Tt)).astype(np.float32),
             "discount": np.ones((Bt, Tt), np.float32), "is_first": first}
    if kept:
        batch["kept"] = is_kept(np.arange(Tt)[None] + np.arange(Bt)[:, None], 2)
    return batch


@pytest.mark.parametrize("algo", ["selfdreamer", "dreamer"])
def test_the_learner_takes_kept_only_when_mask_aware(algo):
    plain = load_config("debug", overrides=[f"agent.algo={algo}"])
    # mask_aware false: a batch with or without `kept` trains the same
    a = Learner.of(plain, 2, "cpu", seed=0).update(_batch(plain))
    b = Learner.of(plain, 2, "cpu", seed=0).update(_batch(plain, kept=False))
    assert a == b
    aware = load_config("debug", overrides=[f"agent.algo={algo}", "agent.mask_aware=true"])
    learner = Learner.of(aware, 2, "cpu", seed=0)
    with pytest.raises(KeyError, match="'kept'.*agent.mask_aware"):
        learner.update(_batch(aware, kept=False))
    c = learner.update(_batch(aware))
    assert np.isfinite(c["model_loss"]) and c["model_kl"] != a["model_kl"]
    bad = _batch(aware)
    bad["kept"] = bad["kept"][:, :-1]
    with pytest.raises(ValueError, match="batch kept"):
        learner.update(bad)


def test_a_mask_aware_edge_acts_as_its_world_model_trains():
    """policy_step: at a masked step the padded frame is not read (the prior's state, exactly the
    learner's scan with `kept`); at a kept step it is. The prior head travels to the edge."""
    from selfdreamer.common.policy import Policy, policy_step
    from selfdreamer.common.weights import fingerprint
    cfg = load_config("debug")
    torch.manual_seed(0)
    policy = Policy(cfg.model, A, mask_aware=True).eval()
    plain = Policy(cfg.model, A)
    assert any(n.startswith("rssm.img_out.") for n in policy.edge_tensors())
    assert not any(n.startswith("rssm.img_out.") for n in plain.edge_tensors())
    assert fingerprint(cfg.model, A, True) != fingerprint(cfg.model, A)
    size = cfg.model.encoder.image_size
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 255, (4, 1, size, size, 3), dtype=np.uint8)
    other = rng.integers(0, 255, (1, size, size, 3), dtype=np.uint8)
    kept = [True, False, True, False]

    def run(replace_at=None):
        carry, states = None, []
        for i in range(4):
            obs = other if i == replace_at else frames[i]
            torch.manual_seed(10 + i)
            carry, _ = policy_step(policy, carry, obs, np.array([i == 0]), sample=False, kept=np.array([kept[i]]))
            states.append(torch.cat([carry.state.mean, carry.state.stoch, carry.state.deter], -1))
        return states

    base = run()
    assert all(torch.equal(a, b) for a, b in zip(base, run(replace_at=1)))        # masked: frame unread
    assert not torch.equal(base[2], run(replace_at=2)[2])                         # kept: frame read
    with pytest.raises(ValueError, match="kept"):
        policy_step(policy, None, frames[0], np.array([True]), sample=False)

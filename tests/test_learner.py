"""The learner: every algorithm trains, seeded updates are deterministic, the bookkeeping follows the reference."""
import numpy as np
import pytest
import torch

from selfdreamer.cloud.learn import Learner
from selfdreamer.common.config import load_config
from selfdreamer.common.layers import l2_normalize

A = 2


def _cfg(algo="selfdreamer", *extra):
    over = [f"agent.algo={algo}"] + (["model.rssm.posterior=embed"] if algo == "tpc" else [])
    return load_config("debug", overrides=over + list(extra))


def _batch(cfg, seed=0):
    rng = np.random.default_rng(seed)
    B, T = cfg.train.batch, cfg.train.length
    first = np.zeros((B, T), bool)
    first[:, 0] = True
    first[0, T // 2] = True
    action = rng.uniform(-1, 1, (B, T, A)).astype(np.float32)
    action[first] = 0
    return {"image": rng.integers(0, 255, (B, T, 64, 64, 3), dtype=np.uint8), "action": action,
            "reward": rng.normal(size=(B, T)).astype(np.float32),
            "discount": np.ones((B, T), np.float32), "is_first": first}


def _params(learner):
    return {f"{m}.{n}": p.detach().clone() for m, mod in learner.modules.items()
            for n, p in mod.state_dict().items()}


EXPECTED = {
    "selfdreamer": {"kl_loss", "reward_loss", "swav_loss", "temp_loss", "norm_loss", "act_action_loss",
                    "act_transition_loss"},
    "dreamerpro": {"kl_loss", "reward_loss", "swav_loss", "temp_loss", "norm_loss"},
    "dreamer": {"kl_loss", "reward_loss", "image_loss"},
    "tpc": {"reward_loss", "tpc_loss", "csc_loss", "spc_loss"},
}


@pytest.mark.parametrize("algo", sorted(EXPECTED))
def test_every_algorithm_trains_with_finite_losses(algo):
    cfg = _cfg(algo)
    learner = Learner.of(cfg, A, "cpu", seed=0)
    before = _params(learner)
    for i in range(3):
        metrics = learner.update(_batch(cfg, seed=i))
    losses = {k for k in metrics if k.endswith("_loss")}
    assert losses == EXPECTED[algo] | {"model_loss", "actor_loss", "critic_loss"}, losses
    assert all(np.isfinite(v) for v in metrics.values()), metrics
    assert {"model_grad_norm", "actor_grad_norm", "critic_grad_norm"} <= set(metrics)
    assert learner.updates == 3 and metrics["updates"] == 3
    after = _params(learner)
    assert not torch.equal(before["policy.actor.mean.weight"], after["policy.actor.mean.weight"])
    assert not torch.equal(before["policy.rssm.gru.layer.weight"], after["policy.rssm.gru.layer.weight"])


@pytest.mark.parametrize("algo", sorted(EXPECTED))
def test_each_algorithm_is_one_object_with_its_terms_and_modules(algo):
    learner = Learner.of(_cfg(algo), A, "cpu", seed=0)
    assert learner.algorithm.name == algo
    assert {f"{k}_loss" for k in learner.scales} == EXPECTED[algo]          # a scale for every term
    shared = {"policy", "reward_head", "critic", "target_critic"}
    assert set(learner.modules) == shared | set(learner.algorithm.modules)
    assert all(getattr(learner, name) is module for name, module in learner.algorithm.modules.items())


def test_seeded_update_is_deterministic_on_cpu():
    cfg = _cfg()
    batch = _batch(cfg)
    a = Learner.of(cfg, A, "cpu", seed=3)
    torch.manual_seed(123)                     # the global RNG must not matter
    b = Learner.of(cfg, A, "cpu", seed=3)
    c = Learner.of(cfg, A, "cpu", seed=4)
    ma = [a.update(batch) for _ in range(2)]
    torch.rand(10)
    mb = [b.update(batch) for _ in range(2)]
    mc = [c.update(batch) for _ in range(2)]
    assert ma == mb
    pa, pb, pc = _params(a), _params(b), _params(c)
    for name in pa:
        assert torch.equal(pa[name], pb[name]), name
    assert not torch.equal(pa["policy.actor.mean.weight"], pc["policy.actor.mean.weight"])
    assert ma != mc


def test_state_dict_round_trip_continues_identically():
    cfg = _cfg()
    a = Learner.of(cfg, A, "cpu", seed=0)
    a.update(_batch(cfg, 0))
    state = a.state_dict()
    b = Learner.of(cfg, A, "cpu", seed=99)
    b.load_state_dict(state)
    assert b.updates == 1
    assert a.update(_batch(cfg, 1)) == b.update(_batch(cfg, 1))
    pa, pb = _params(a), _params(b)
    assert all(torch.equal(pa[n], pb[n]) for n in pa)
    with pytest.raises(ValueError, match="algo"):
        Learner.of(_cfg("dreamer"), A, "cpu").load_state_dict(state)


def test_prototype_freeze_then_training():
    cfg = _cfg("dreamerpro", "agent.proto.freeze_iters=2")
    learner = Learner.of(cfg, A, "cpu", seed=0)
    wd = cfg.agent.optim.weight_decay
    for i in range(3):
        before = learner.proto.prototypes.detach().clone()
        learner.update(_batch(cfg, i))
        frozen_value = l2_normalize(before) * (1 - wd)       # in-place normalise, decay, no Adam step
        moved = not torch.allclose(learner.proto.prototypes.detach(), frozen_value, atol=1e-7, rtol=0)
        assert moved == (i >= 2), (i, moved)


def test_ema_target_is_hard_copied_then_averaged():
    cfg = _cfg("dreamerpro")
    learner = Learner.of(cfg, A, "cpu", seed=0)
    enc, ema = learner.policy.encoder, learner.ema_encoder
    assert not torch.equal(enc.convs[0].weight, ema.convs[0].weight)      # separate random init
    learner.update(_batch(cfg, 0))
    assert all(torch.equal(p, q) for p, q in zip(enc.parameters(), ema.parameters()))
    assert torch.equal(learner.proto.obs_proj.weight, learner.proto.ema_obs_proj.weight)
    prev_ema = [p.detach().clone() for p in ema.parameters()]
    learner.update(_batch(cfg, 1))
    tau = cfg.agent.proto.ema_tau
    for p, q, old in zip(enc.parameters(), ema.parameters(), prev_ema):
        torch.testing.assert_close(q, tau * p + (1 - tau) * old)


def test_slow_target_critic_copied_every_n_updates():
    cfg = _cfg("dreamer", "agent.behavior.slow_target_update=2")
    learner = Learner.of(cfg, A, "cpu", seed=0)
    same = lambda: all(torch.equal(p, q) for p, q in zip(learner.critic.parameters(),
                                                         learner.target_critic.parameters()))
    assert not same()
    flags = []
    for i in range(4):
        learner.update(_batch(cfg, i))
        flags.append(same())
    # copies after updates 0 and 2 (then the critic steps again on 1 and 3)
    assert flags == [True, False, True, False]


def test_actor_optimizer_steps_only_the_actor():
    cfg = _cfg("selfdreamer", "agent.optim.model_lr=0", "agent.optim.critic_lr=0",
               "agent.optim.weight_decay=0")
    learner = Learner.of(cfg, A, "cpu", seed=0)
    before = _params(learner)
    learner.update(_batch(cfg))
    after = _params(learner)
    changed = {n for n in before if not torch.equal(before[n], after[n])}
    # the prototypes are renormalised in place and the EMA is copied at update 0: not optimiser steps
    changed -= {"proto.prototypes"} | {n for n in changed if n.startswith(("ema_encoder.", "proto.ema_obs_proj.",
                                                                           "target_critic."))}
    assert changed and all(n.startswith("policy.actor.") for n in changed), changed
    assert {id(p) for p in learner.actor_opt.params} == {id(p) for p in learner.policy.actor.parameters()}
    model_ids = {id(p) for p in learner.model_opt.params}
    assert not model_ids & {id(p) for p in learner.policy.actor.parameters()}
    assert not model_ids & {id(p) for p in learner.critic.parameters()}
    assert not model_ids & {id(p) for p in learner.ema_encoder.parameters()}


def test_bad_batches_and_configs_are_named():
    cfg = _cfg()
    learner = Learner.of(cfg, A, "cpu")
    batch = _batch(cfg)
    with pytest.raises(ValueError, match="action"):
        learner.update(dict(batch, action=batch["action"][..., :1]))
    with pytest.raises(ValueError, match="image"):
        learner.update(dict(batch, image=batch["image"].astype(np.float32)))
    with pytest.raises(KeyError, match="is_first"):
        learner.update({k: v for k, v in batch.items() if k != "is_first"})
    assert load_config("debug", overrides=["agent.algo=tpc"]).model.rssm.posterior == "embed"
    with pytest.raises(ValueError, match="model.rssm.posterior=embed"):
        Learner.of(load_config("debug", overrides=["agent.algo=tpc", "model.rssm.posterior=full"]), A, "cpu")


def test_bf16_autocast_path_keeps_state_and_losses_float32():
    """On CUDA with train.precision=bf16 the networks run under bf16 autocast; CPU autocast runs the
    same code here (no GPU in CI), so dtype mistakes show up without one."""
    from selfdreamer.common.encoder import preprocess_image
    cfg = _cfg("selfdreamer")
    learner = Learner.of(cfg, A, "cpu", seed=0)
    learner.amp_enabled = True
    batch = _batch(cfg)
    metrics = learner.update(batch)
    assert all(np.isfinite(v) for v in metrics.values()), metrics
    with learner.amp():
        embed = learner.policy.encoder(preprocess_image(torch.from_numpy(batch["image"])))
        post, prior = learner.policy.rssm.observe(embed, torch.from_numpy(batch["action"]),
                                                  torch.from_numpy(batch["is_first"]))
    assert embed.dtype == torch.bfloat16                       # the convolutions ran in bf16
    for x in (post.deter, post.stoch, post.mean, post.std, prior.mean, prior.std):
        assert x.dtype == torch.float32                        # the recurrence and distributions did not

"""Evaluation acts on a generator of its own (issue 21, part 2): policy_step(generator=) draws
nothing from torch's global RNG, and an Actor with act_seed plays the same eval episode whatever
the global RNG's state."""
import threading

import numpy as np
import torch

from selfdreamer.common.config import load_config
from selfdreamer.common.policy import Policy, policy_step
from selfdreamer.edge.actor import Actor
from selfdreamer.edge.episode import EpisodeMeta
from selfdreamer.edge.env_factory import make_env


def _policy(cfg, action_dim=1):
    torch.manual_seed(0)
    return Policy(cfg.model, action_dim).eval()


def test_policy_step_with_a_generator_leaves_the_global_rng_alone():
    cfg = load_config("debug")
    policy = _policy(cfg, 2)
    obs = np.random.default_rng(0).integers(0, 255, (3, 64, 64, 3), dtype=np.uint8)
    first = np.ones(3, bool)
    out = []
    for global_seed in (1, 2):
        torch.manual_seed(global_seed)
        before = torch.get_rng_state()
        g = torch.Generator().manual_seed(7)
        for sample in (False, True):
            carry, action = policy_step(policy, None, obs, first, sample=sample, generator=g)
            out.append((action, carry.state.stoch.numpy()))
        assert torch.equal(torch.get_rng_state(), before)          # nothing drawn from the global stream
    assert all(np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1]) for a, b in zip(out[:2], out[2:]))
    torch.manual_seed(1)
    _, plain = policy_step(policy, None, obs, first, sample=False)
    torch.manual_seed(2)
    _, other = policy_step(policy, None, obs, first, sample=False)
    assert not np.array_equal(plain, other)                        # without one: the global RNG decides


class _Weights:
    def __init__(self, policy):
        self.policy = policy

    def current(self):
        return self.policy, 0


def test_an_eval_actor_with_act_seed_plays_the_same_episode_whatever_ran_before():
    cfg = load_config("debug", overrides=["env.task=cartpole_balance", "env.render=fast", "env.time_limit=20"])
    policy = _policy(cfg)
    rets = []
    for global_seed in (3, 4):
        torch.manual_seed(global_seed)
        with make_env(cfg.env, seed=11, eval=True) as env:
            actor = Actor(env, _Weights(policy), None, EpisodeMeta("r", "e", env.task, env.period, env.phase),
                          cfg.edge.chunk_steps, seed=0, act_seed=11)
            rets.append([actor.run_episode(threading.Event(), eval=True).ret for _ in range(2)])
    assert rets[0] == rets[1]

"""Behaviour learning in imagination (reference section 5; agent.py ActorCritic, other.py lambda_return).

From every posterior state of the (doubled) batch, flattened to N starts, roll the prior forward
for H = 15 steps with a_t = pi(sg(feat_t)).rsample(), keeping the feature of the start state and
of the 14 imagined successors (the 15th successor is never used, so it is not computed).
  r_t = reward_head(feat_t), v_t = slow_target_critic(feat_t), gamma_t = 0.99 (no discount head)
  R_t = r_t + gamma [(1 - lam) v_{t+1} + lam R_{t+1}],  R_{H-2} = r_{H-2} + gamma v_{H-1}
  w_t = prod_{s<t} gamma                                          (stop-gradient)
  actor  = -mean_{t<H-1} w_t (R_t + eta H[pi(.|sg(feat_t))])     dynamics backprop through R
  critic = mean_{t<H-1} w_t (-log N(sg(R_t); v(sg(feat_t)), 1))
The actor's gradient flows through the world model and the target critic into the actions; the
learner takes the gradient of the actor loss w.r.t. the actor's parameters only.
"""
from __future__ import annotations

import torch

from selfdreamer.common.dists import TanhNormal, unit_normal_nll
from selfdreamer.common.heads import MLP, ActorHead
from selfdreamer.common.rssm import RSSM, State


def imagine(rssm: RSSM, actor: ActorHead, start: State, horizon: int) -> tuple[torch.Tensor, TanhNormal]:
    """start: State of (N, ...) tensors -> feats (H, N, F) and the policy at every feat (H, N, A)."""
    state = start
    feats, means, stds = [], [], []
    for t in range(horizon):
        feat = rssm.get_feat(state)
        dist = actor(feat.detach())
        feats.append(feat)
        means.append(dist.mean)
        stds.append(dist.std)
        if t < horizon - 1:
            state = rssm.img_step(state, dist.rsample())
    return torch.stack(feats), TanhNormal(torch.stack(means), torch.stack(stds))


def lambda_return(reward: torch.Tensor, value: torch.Tensor, pcont: torch.Tensor,
                  bootstrap: torch.Tensor, lam: float) -> torch.Tensor:
    """Time-major (T, ...) TD(lambda) returns, exactly the reference's lambda_return(axis=0)."""
    assert reward.shape == value.shape == pcont.shape, (reward.shape, value.shape, pcont.shape)
    next_values = torch.cat([value[1:], bootstrap[None]], 0)
    inputs = reward + pcont * next_values * (1.0 - lam)
    ret, out = bootstrap, []
    for t in reversed(range(reward.shape[0])):
        ret = inputs[t] + pcont[t] * lam * ret
        out.append(ret)
    return torch.stack(out[::-1], 0)


def behavior_losses(feats: torch.Tensor, policy: TanhNormal, reward_head: MLP, critic: MLP,
                    target_critic: MLP, gamma: float, lam: float, actor_ent: float,
                    entropy_samples: int, amp) -> tuple[torch.Tensor, torch.Tensor, dict]:
    """-> (actor_loss, critic_loss, metrics). `amp` is the autocast context factory for networks."""
    with amp():
        reward = reward_head(feats).float()                      # (H, N), mode of Normal(r, 1)
        value = target_critic(feats).float()
    disc = torch.full_like(reward, gamma)
    target = lambda_return(reward[:-1], value[:-1], disc[:-1], value[-1], lam)   # (H-1, N)
    weight = torch.cumprod(torch.cat([torch.ones_like(disc[:1]), disc[:-1]], 0), 0).detach()
    head = TanhNormal(policy.mean[:-1], policy.std[:-1])
    ent = head.entropy(entropy_samples)                           # (H-1, N)
    actor_loss = -(weight[:-1] * (target + actor_ent * ent)).mean()
    with amp():
        v = critic(feats[:-1].detach()).float()
    critic_loss = (unit_normal_nll(target.detach(), v) * weight[:-1]).mean()
    metrics = {"actor_ent": ent.detach().mean(), "reward_mean": reward.detach().mean(),
               "reward_std": reward.detach().std(), "critic_slow": value.detach().mean(),
               "critic_target": target.detach().mean(), "critic": v.detach().mean()}
    return actor_loss, critic_loss, metrics

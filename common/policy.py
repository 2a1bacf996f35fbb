"""The edge's part of the model (encoder + RSSM + actor) and its one inference function.

    policy = Policy(cfg.model, action_dim)
    carry = policy.initial(batch)
    carry, action = policy_step(policy, carry, obs_uint8, is_first, sample=True)

    policy = Policy(cfg.model, action_dim, mask_aware=True)     # agent.mask_aware
    carry, action = policy_step(policy, carry, obs_uint8, is_first, sample=True, kept=kept)

The carry is (latent state, last action). At step i the observation o_i was produced by the
previous action, so the posterior step reads exactly that pair, as the training scan does; where
is_first the carry is zeroed first (a new episode), like the reference's `reset` handling.
A mask-aware policy (agent.mask_aware) acts as its world model trains: at a masked step (`kept`
False, the frame padded) the latent state is the prior's (img_step), so the padded frame is not
read; it carries the prior head to the edge for that, which changes its fingerprint.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch
from torch import nn

from .config.model import ModelConfig
from .encoder import ConvEncoder, preprocess_image
from .heads import ActorHead
from .rssm import RSSM, State, map_state


def map2(fn, a: State, b: State) -> State:
    return State(*(fn(x, y) for x, y in zip(a, b)))


class Carry(NamedTuple):
    state: State
    action: torch.Tensor


class Policy(nn.Module):
    """Encoder + RSSM + actor. The learner builds one of these and trains its modules in place,
    so the parameters an edge receives are exactly the ones the learner optimises."""

    def __init__(self, model_cfg: ModelConfig, action_dim: int, mask_aware: bool = False):
        super().__init__()
        if action_dim < 1:
            raise ValueError(f"action_dim must be >= 1, got {action_dim}")
        self.model_cfg, self.action_dim, self.mask_aware = model_cfg, int(action_dim), bool(mask_aware)
        e, r, a = model_cfg.encoder, model_cfg.rssm, model_cfg.actor
        self.encoder = ConvEncoder(e.depth, tuple(e.kernels), e.act, e.image_size)
        self.rssm = RSSM(self.encoder.out_dim, self.action_dim, r.deter, r.hidden, r.stoch,
                         r.min_std, r.act, r.posterior)
        self.actor = ActorHead(self.rssm.feat_dim, self.action_dim, a.layers, a.units, a.act,
                               a.min_std, a.init_std, a.mean_scale, a.mode_samples)

    @property
    def device(self) -> torch.device:
        return self.actor.mean.weight.device

    def edge_prefixes(self) -> tuple[str, ...]:
        return ("encoder.", *(f"rssm.{m}." for m in self.rssm.edge_modules(prior=self.mask_aware)), "actor.")

    def edge_tensors(self) -> dict[str, torch.Tensor]:
        """Exactly the parameters that policy_step reads, by name (the prior head is left out
        unless the posterior needs the prior's std, as TPC's does)."""
        prefixes = self.edge_prefixes()
        return {n: p for n, p in self.named_parameters() if n.startswith(prefixes)}

    def initial(self, batch: int) -> Carry:
        return Carry(self.rssm.initial(batch, self.device),
                     torch.zeros(batch, self.action_dim, device=self.device))


def _as_tensor(x, device, name: str) -> torch.Tensor:
    t = torch.as_tensor(np.asarray(x) if not isinstance(x, torch.Tensor) else x)
    return t.to(device, non_blocking=True)


@torch.no_grad()
def policy_step(policy: Policy, carry: Carry | None, obs, is_first, sample: bool, kept=None,
                generator: torch.Generator | None = None) -> tuple[Carry, np.ndarray]:
    """One acting step for a batch of B environments.

    obs: uint8 (B, H, W, 3), the padded observation; is_first: bool (B,), true on an episode's
    first step; sample: True draws from the actor (training), False takes its mode (evaluation).
    kept: bool (B,), whether each step's frame was kept (read only by a mask-aware policy, which
    then needs it: at a masked step it takes the prior instead of reading the padded frame).
    generator: draw the latent samples and the action from it instead of torch's global RNG
    (evaluation acts on its own, seeded from its eval seed, so it neither shifts nor depends on
    what training drew). Returns the new carry and the action as float32 numpy (B, A) in [-1, 1]."""
    obs = _as_tensor(obs, policy.device, "obs")
    size = policy.encoder.image_size
    if obs.dtype != torch.uint8 or obs.ndim != 4 or tuple(obs.shape[1:]) != (size, size, 3):
        raise ValueError(f"obs: expected uint8 (B, {size}, {size}, 3), got {obs.dtype} {tuple(obs.shape)}")
    B = obs.shape[0]
    first = _as_tensor(is_first, policy.device, "is_first").bool().reshape(-1)
    if first.shape[0] != B:
        raise ValueError(f"is_first: expected shape ({B},), got {tuple(first.shape)}")
    if carry is None:
        carry = policy.initial(B)
    if carry.action.shape != (B, policy.action_dim):
        raise ValueError(f"carry: batch/action shape {tuple(carry.action.shape)} != ({B}, {policy.action_dim})")
    keep = (~first).float()[:, None]
    state = map_state(lambda x: x * keep, carry.state)
    embed = policy.encoder(preprocess_image(obs))
    post = policy.rssm.obs_step(state, carry.action * keep, embed, sample=True, generator=generator)
    if policy.mask_aware:
        if kept is None:
            raise ValueError("kept: a mask-aware policy (agent.mask_aware) needs each step's kept flag")
        kept = _as_tensor(kept, policy.device, "kept").bool().reshape(-1)
        if kept.shape[0] != B:
            raise ValueError(f"kept: expected shape ({B},), got {tuple(kept.shape)}")
        masked = (~kept & ~first)[:, None]                       # a first step reads its frame always
        if masked.any():
            prior = policy.rssm.img_step(state, carry.action * keep, sample=True, generator=generator)
            post = map2(lambda p, q: torch.where(masked, q, p), post, prior)
    dist = policy.actor(policy.rssm.get_feat(post))
    action = dist.rsample(generator) if sample else dist.mode(policy.actor.mode_samples, generator)
    return Carry(post, action), action.float().cpu().numpy()

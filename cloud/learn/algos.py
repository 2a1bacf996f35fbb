"""One object per algorithm (cfg.agent.algo): what it adds to the shared world model.

The learner (learner.py) owns what every algorithm shares: the policy (encoder, RSSM, actor), the
reward head, the critic and its slow copy, the KL and reward terms, behaviour learning, the
optimisers and the order of an update. An Algorithm holds the rest:

| algo | views | its loss terms | its modules | in place, outside the gradient computation |
|---|---|---|---|---|
| `dreamer` | one | image | decoder | |
| `dreamerpro` | two shifted | swav, temp, norm | proto, ema_encoder | prototypes normalised, frozen, EMA target |
| `selfdreamer` | as dreamerpro | + act_action, act_transition (x agent.act.scale; warm-up dropped) | + act (own lr group) | as dreamerpro |
| `tpc` | one | tpc, csc, spc (no KL) | | |

`scales` weighs every term the world model's loss sums (the shared reward and KL included);
`model_params` join the world-model optimiser's main group and `param_groups` are extra groups of
it. `losses(x, amp, section)` runs inside the (possibly compiled) gradient computation, so it only
computes; the hooks do the in-place work around it.
"""
from __future__ import annotations

from typing import Callable, NamedTuple

import torch
from torch import nn

from selfdreamer.common.config import AgentConfig, ModelConfig
from selfdreamer.common.encoder import ConvEncoder
from selfdreamer.common.policy import Policy
from selfdreamer.common.rssm import State

from .augment import random_shift
from .losses import ConvDecoder, DualPrototypes, PrototypeHead, act_losses, image_loss, proto_losses, tpc_losses
from .losses.act import transition_pairs

Losses = tuple[dict[str, torch.Tensor], dict[str, torch.Tensor]]      # terms (unscaled), metrics


class Forward(NamedTuple):
    """The world model's forward pass on a (view-doubled) batch, what every loss term reads."""
    image: torch.Tensor          # preprocessed frames (B', T, 3, H, W)
    embed: torch.Tensor          # encoder output (B', T, E)
    post: State
    prior: State
    feat: torch.Tensor           # posterior feature (B', T, F)
    action: torch.Tensor         # (B', T, A)
    is_first: torch.Tensor       # (B', T)


class Algorithm:
    name = ""
    views = False                # two randomly shifted copies of every sequence, rows [0, B) and [B, 2B)
    kl = True                    # the KL-balanced posterior/prior term

    def __init__(self, model: ModelConfig, agent: AgentConfig, action_dim: int, policy: Policy):
        self.agent, self.policy = agent, policy
        self.modules: dict[str, nn.Module] = {}
        s = agent.loss_scales
        self.scales: dict[str, float] = {"reward": s.reward, **({"kl": s.kl} if self.kl else {})}

    def model_params(self) -> list[nn.Parameter]:
        """Trained parameters of this algorithm's modules in the world-model optimiser's main group."""
        return []

    def param_groups(self, model_lr: float) -> list[dict]:
        """Further parameter groups of the world-model optimiser."""
        return []

    def inputs(self, image, action, reward, is_first, kept):
        """The batch the world model sees (DreamerPro: two views)."""
        return image, action, reward, is_first, kept

    def losses(self, x: Forward, amp: Callable, section: Callable) -> Losses:
        return {}, {}

    # in-place bookkeeping, outside the gradient computation; `updates` counts finished updates
    def before_pass(self, updates: int) -> None:
        """Before the world model's forward pass."""

    def after_backward(self, updates: int) -> None:
        """With the world model's gradients in .grad, before its optimiser steps."""

    def after_model_step(self, updates: int) -> None:
        """After the world-model optimiser's step."""


class Dreamer(Algorithm):
    """DreamerV2: a conv decoder and the image reconstruction instead of prototypes."""
    name = "dreamer"

    def __init__(self, model, agent, action_dim, policy):
        super().__init__(model, agent, action_dim, policy)
        d = model.decoder
        self.decoder = ConvDecoder(policy.rssm.feat_dim, d.depth, tuple(d.kernels), d.act)
        if self.decoder.image_size != model.encoder.image_size:
            raise ValueError(f"model.decoder.kernels {d.kernels} produce {self.decoder.image_size}px "
                             f"images, not {model.encoder.image_size}")
        self.modules["decoder"] = self.decoder
        self.scales["image"] = agent.loss_scales.image

    def model_params(self):
        return list(self.decoder.parameters())

    def losses(self, x, amp, section):
        with section("wm_losses"), amp():
            return {"image": image_loss(self.decoder, x.feat, x.image)}, {}


class TPC(Algorithm):
    """TPC: the posterior from the embedding alone (model.rssm.posterior=embed), contrastive terms, no KL."""
    name = "tpc"
    kl = False

    def __init__(self, model, agent, action_dim, policy):
        super().__init__(model, agent, action_dim, policy)
        t = agent.tpc
        self.scales.update(tpc=t.scale_tpc, csc=t.scale_csc, spc=t.scale_spc)

    def losses(self, x, amp, section):
        with section("wm_losses"):
            return tpc_losses(x.post.mean, x.prior.mean, x.prior.std, self.agent.tpc.perturb_std,
                              self.agent.proto.warm_up), {}


class DreamerPro(Algorithm):
    """Two shifted views, SwAV prototypes against an EMA target (encoder + obs_proj)."""
    name = "dreamerpro"
    views = True

    def __init__(self, model, agent, action_dim, policy):
        super().__init__(model, agent, action_dim, policy)
        e, p = model.encoder, agent.proto
        self.proto = PrototypeHead(policy.encoder.out_dim, policy.rssm.feat_dim, p.num_prototypes, p.dim)
        self.ema_encoder = ConvEncoder(e.depth, tuple(e.kernels), e.act, e.image_size)
        self.ema_encoder.requires_grad_(False)
        self.modules.update(proto=self.proto, ema_encoder=self.ema_encoder)
        s = agent.loss_scales
        self.scales.update(swav=s.swav, temp=s.temp, norm=s.norm)

    def model_params(self):
        return [p for p in self.proto.parameters() if p.requires_grad]

    def inputs(self, image, action, reward, is_first, kept):
        image = random_shift(_twice(image), self.agent.proto.aug_max_delta)    # channels-last memory
        action, reward, is_first = (torch.cat([x, x], 0) for x in (action, reward, is_first))
        return image, action, reward, is_first, None if kept is None else torch.cat([kept, kept], 0)

    def losses(self, x, amp, section):
        p = self.agent.proto
        with section("proto"):
            with torch.no_grad(), amp():
                ema_embed = self.ema_encoder(x.image)
            return proto_losses(self.proto, x.embed, x.feat, self.proto.target(ema_embed), p.temperature,
                                p.sinkhorn_eps, p.sinkhorn_iters, p.warm_up), {}

    def before_pass(self, updates):
        self.proto.normalize_prototypes_()             # in place; its gradient reaches the raw parameter

    def after_backward(self, updates):
        if updates < self.agent.proto.freeze_iters:
            self.proto.prototypes.grad.zero_()         # frozen prototypes: zero gradient (decay still applies)

    @torch.no_grad()
    def after_model_step(self, updates):
        """theta_ema <- tau theta + (1 - tau) theta_ema for the encoder and obs_proj; a copy after update 0."""
        tau = 1.0 if updates == 0 else self.agent.proto.ema_tau
        pairs = [*zip(self.ema_encoder.parameters(), self.policy.encoder.parameters()),
                 *zip(self.proto.ema_obs_proj.parameters(), self.proto.obs_proj.parameters())]
        torch._foreach_lerp_([d for d, _ in pairs], [s for _, s in pairs], tau)


class SelfDreamer(DreamerPro):
    """DreamerPro + the action-transition dual prototypes (losses/act.py), their own lr group."""
    name = "selfdreamer"

    def __init__(self, model, agent, action_dim, policy):
        super().__init__(model, agent, action_dim, policy)
        self.act = DualPrototypes(action_dim, model.rssm.deter, agent.act.num_prototypes)
        self.modules["act"] = self.act
        a = agent.act                                  # agent.act.scale weighs both terms
        self.scales.update(act_action=a.scale * a.scale_action, act_transition=a.scale * a.scale_transition)

    def param_groups(self, model_lr):
        return [{"params": list(self.act.parameters()), "lr": self.agent.act.lr or model_lr}]

    def losses(self, x, amp, section):
        losses, metrics = super().losses(x, amp, section)
        with section("act"):
            pairs = transition_pairs(x.action, x.post.deter, x.is_first, self.agent.proto.warm_up)  # no warm-up
            out = act_losses(self.act.action, self.act.transition, *pairs, reduction=self.agent.act.reduction)
            losses["act_action"], losses["act_transition"] = out.pop("act_action"), out.pop("act_transition")
        return losses, {**metrics, **out}


def _twice(image: torch.Tensor) -> torch.Tensor:
    """[image; image] along the batch, in the channels-last memory preprocess_image leaves it in
    (a plain memory copy, not a transposing one)."""
    nhwc = image.permute(0, 1, 3, 4, 2)
    return torch.cat([nhwc, nhwc], 0).permute(0, 1, 4, 2, 3)


ALGORITHMS: dict[str, type[Algorithm]] = {a.name: a for a in (SelfDreamer, DreamerPro, Dreamer, TPC)}


def make_algorithm(model: ModelConfig, agent: AgentConfig, action_dim: int, policy: Policy) -> Algorithm:
    if agent.algo not in ALGORITHMS:
        raise ValueError(f"agent.algo: {agent.algo!r} is not a choice (allowed: {', '.join(ALGORITHMS)})")
    return ALGORITHMS[agent.algo](model, agent, action_dim, policy)

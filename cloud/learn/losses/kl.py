"""KL balancing with free nats (reference section 4, nets.py kl_loss with forward=False).

    lhs = KL(q || sg(p))   trains the posterior, weight 1 - balance
    rhs = KL(sg(q) || p)   trains the prior,     weight balance
    loss = (1-b) max(mean lhs, free) + b max(mean rhs, free)      (free_avg: clamp after averaging)
    loss = (1-b) mean max(lhs, free) + b mean max(rhs, free)      (free_avg False)
Both KLs are summed over the latent dimensions (MultivariateNormalDiag) and averaged over every
(batch, time) step: no warm-up here.
"""
from __future__ import annotations

import torch

from selfdreamer.common.dists import diag_gaussian_kl
from selfdreamer.common.rssm import State


def kl_balance(post: State, prior: State, balance: float, free: float, free_avg: bool = True
               ) -> tuple[torch.Tensor, torch.Tensor]:
    """-> (loss, value) where value = KL(q || p) per step, shape (B, T), for logging."""
    qm, qs, pm, ps = (x.float() for x in (post.mean, post.std, prior.mean, prior.std))
    lhs = diag_gaussian_kl(qm, qs, pm.detach(), ps.detach())
    rhs = diag_gaussian_kl(qm.detach(), qs.detach(), pm, ps)
    if free_avg:
        loss_lhs, loss_rhs = lhs.mean().clamp(min=free), rhs.mean().clamp(min=free)
    else:
        loss_lhs, loss_rhs = lhs.clamp(min=free).mean(), rhs.clamp(min=free).mean()
    loss = (1.0 - balance) * loss_lhs + balance * loss_rhs
    return loss, lhs.detach()

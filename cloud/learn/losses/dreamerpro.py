"""DreamerPro's prototype losses (reference section 3; nets.py sinkhorn / proto_loss), in float32.

Views: the batch is two augmented copies of the same sequences, rows [0, B) and [B, 2B).
  z = l2n(obs_proj(embed)), y = l2n(feat_proj(posterior feature)), zt = l2n(ema_proj(ema_encoder(x)))
  C = the K x D prototypes, l2-normalised *in place* before every loss (so their gradient reaches
      the raw parameter, with no gradient through the normalisation, as in SwAV).
  t < warm_up is dropped from swav and temp (not from norm).
  Q^v = Sinkhorn-Knopp(C zt^v) per view, over N = B * (T - warm_up) samples, eps 0.0125, 3 iters.
  swav = -1/2 mean sum_k Q^2 log softmax(C z^1 / tau) - 1/2 mean sum_k Q^1 log softmax(C z^2 / tau)
  temp = -mean sum_k [Q^1; Q^2] log softmax(C y / tau)           (same view as the feature)
  norm = mean (|z_raw| - 1)^2 + mean (|y_raw| - 1)^2              (all steps, both views)
"""
from __future__ import annotations

import math

import torch
from torch import nn

from selfdreamer.common.layers import dense, l2_normalize


def sinkhorn(scores: torch.Tensor, eps: float, iters: int) -> torch.Tensor:
    """scores (N, K) -> Q (N, K): each row a distribution over the K prototypes.

    Log-space Sinkhorn-Knopp exactly as the reference, which holds Q as K x N: softmax over all
    K*N entries of scores / eps; then `iters` times scale each prototype's total to 1/K and each
    sample's total to 1/N; finally multiply by N. Float32, no gradient."""
    with torch.no_grad():
        N, K = scores.shape
        log_q = torch.log_softmax((scores.float() / eps).reshape(-1), 0).reshape(N, K)
        for _ in range(iters):
            log_q = log_q - torch.logsumexp(log_q, 0, keepdim=True) - math.log(K)   # prototype sums
            log_q = log_q - torch.logsumexp(log_q, 1, keepdim=True) - math.log(N)   # sample sums
        return torch.exp(log_q + math.log(N))


class PrototypeHead(nn.Module):
    """obs_proj, feat_proj and the prototypes, plus the EMA copy of obs_proj (target branch)."""

    def __init__(self, embed_dim: int, feat_dim: int, num_prototypes: int, dim: int):
        super().__init__()
        self.obs_proj = dense(embed_dim, dim)
        self.feat_proj = dense(feat_dim, dim)
        self.ema_obs_proj = dense(embed_dim, dim).requires_grad_(False)
        self.prototypes = nn.Parameter(torch.randn(num_prototypes, dim))     # N(0, 1), float32

    @torch.no_grad()
    def normalize_prototypes_(self) -> None:
        self.prototypes.copy_(l2_normalize(self.prototypes))

    def target(self, ema_embed: torch.Tensor) -> torch.Tensor:
        with torch.no_grad():
            return l2_normalize(self.ema_obs_proj(ema_embed.float()).float())


def proto_losses(head: PrototypeHead, embed: torch.Tensor, feat: torch.Tensor, target: torch.Tensor,
                 temperature: float, sinkhorn_eps: float, sinkhorn_iters: int, warm_up: int
                 ) -> dict[str, torch.Tensor]:
    """embed (2B, T, E), feat (2B, T, F) posterior features, target (2B, T, D) = head.target(...).

    Call head.normalize_prototypes_() first (the learner does, once per update). Runs in float32
    even inside a bf16 autocast region."""
    with torch.autocast(embed.device.type, enabled=False):
        return _proto_losses(head, embed, feat, target, temperature, sinkhorn_eps, sinkhorn_iters,
                             warm_up)


def _proto_losses(head, embed, feat, target, temperature, sinkhorn_eps, sinkhorn_iters, warm_up):
    BB, T = embed.shape[:2]
    assert BB % 2 == 0 and feat.shape[:2] == (BB, T) and target.shape[:2] == (BB, T), (
        embed.shape, feat.shape, target.shape)
    assert T > warm_up, f"sequence length {T} must exceed proto warm_up {warm_up}"
    B = BB // 2
    C = head.prototypes
    z_raw = head.obs_proj(embed.float()).float()
    y_raw = head.feat_proj(feat.float()).float()
    z, y = l2_normalize(z_raw), l2_normalize(y_raw)

    log_p_obs = torch.log_softmax((z[:, warm_up:] @ C.t()) / temperature, -1)     # (2B, T', K)
    log_p_feat = torch.log_softmax((y[:, warm_up:] @ C.t()) / temperature, -1)
    scores = (target[:, warm_up:] @ C.t()).detach()
    K = C.shape[0]
    q1 = sinkhorn(scores[:B].reshape(-1, K), sinkhorn_eps, sinkhorn_iters).reshape(B, T - warm_up, K)
    q2 = sinkhorn(scores[B:].reshape(-1, K), sinkhorn_eps, sinkhorn_iters).reshape(B, T - warm_up, K)

    swav = (-0.5 * (q2 * log_p_obs[:B]).sum(-1).mean()
            - 0.5 * (q1 * log_p_obs[B:]).sum(-1).mean())
    temp = -(torch.cat([q1, q2], 0) * log_p_feat).sum(-1).mean()
    norm = ((z_raw.norm(dim=-1) - 1) ** 2).mean() + ((y_raw.norm(dim=-1) - 1) ** 2).mean()
    return {"swav": swav, "temp": temp, "norm": norm}

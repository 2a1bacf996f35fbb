"""The `tpc` baseline's representation losses (reference section 7; TPC/common/nets.py).

With the posterior "embed" (mean_q from the embedding only, std_q = sg(std_p)), on e = mean_q:
  e~ = e + 0.2 eps                        (perturb: tpc yes, csc no, spc yes, as the reference)
  tpc = mean_{i, t>=w} CE_j( log N(e~_{i,t}; mu^p_{j,t}, std^p_{j,t}) , positive j = i )
  csc = -mean_{b, t>=w} log N(e_{b,t}; mu^p_{b,t}, std^p_{b,t})
  spc = mean_{i, all t} CE_j( log N(e~_{i,t}; e_{j,t}, 0.2^2 I) , positive j = i )
Negatives are the other sequences of the batch at the same time step. No KL, no decoder, no views.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F

from selfdreamer.common.dists import normal_log_prob


def _contrastive(x: torch.Tensor, mean: torch.Tensor, std: torch.Tensor) -> torch.Tensor:
    """x, mean, std (B, T, D) -> per-(i, t) cross-entropy (B, T) of classifying x_i among the B
    Gaussians N(mean_j, std_j) of the same step t."""
    B = x.shape[0]
    logits = normal_log_prob(x[:, None], mean[None], std[None]).sum(-1)    # (i, j, T)
    logits = logits.permute(0, 2, 1)                                         # (i, T, j)
    labels = torch.arange(B, device=x.device)[:, None].expand(B, x.shape[1])
    return F.cross_entropy(logits.reshape(-1, B), labels.reshape(-1), reduction="none").reshape(B, -1)


def tpc_losses(post_mean: torch.Tensor, prior_mean: torch.Tensor, prior_std: torch.Tensor,
               perturb_std: float, warm_up: int) -> dict[str, torch.Tensor]:
    with torch.autocast(post_mean.device.type, enabled=False):
        e = post_mean.float()
        pm, ps = prior_mean.float(), prior_std.float()
        e_pert = e + perturb_std * torch.randn_like(e)
        tpc = _contrastive(e_pert, pm, ps)[:, warm_up:].mean()
        csc = -normal_log_prob(e, pm, ps).sum(-1)[:, warm_up:].mean()
        spc = _contrastive(e_pert, e, torch.full_like(e, perturb_std)).mean()
        return {"tpc": tpc, "csc": csc, "spc": spc}

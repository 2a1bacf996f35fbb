"""SelfDreamer's action-transition dual prototypes (ACT), the paper's Eqs. 3-6.

Data. Step i of a sequence holds action[i], the action that LED TO o_i, and h_i, the deterministic
state after that action (h_i = GRU(h_{i-1}, s_{i-1}, action[i])). So the transition caused by
action[i+1] is t = h_{i+1} - h_i: pairs (a, t) = (action[i+1], h_{i+1} - h_i) for i = 0..T-2, kept
only where step i+1 is not an episode start (is_first[i+1]: the state there is reset, and its
action is the zero vector of the reset step, so there is no transition across the boundary).
The learner drops the warm-up, the pairs i < agent.proto.warm_up (1): at a sequence's first step h
comes from the scan's zero initial state, not from the episode's history, and DreamerPro drops that
step from its swav and temp losses too. Both augmented views contribute pairs (same actions,
different h).

Prototypes. k action prototypes c^A in R^n (n = action dim) and k transition prototypes c^T in
R^m (m = deter dim), both initialised N(0, 1); pair i couples c^A_i with c^T_i.
  Eq. 3   sigma(a) = argmin_i D_C(a, c^A_i),   D_C = 1 - S_C,  S_C = cosine similarity
  Eq. 4   J_A = sum_i sum_{a in S^A_i} -D_C(c^A_i, a) + sum_{i<j} D_C(c^A_i, c^A_j)
  Eq. 5   S^T_i = {t_p : a_p in S^A_i}
  Eq. 6   J_T = sum_i sum_{(a,t)} -sg(S_C(c^A_i, a)) D_C(c^T_i, sg(t)) + sum_i sum_{t in S^T_i} -D_C(sg(c^T_i), t)
Losses are -J. With reduction "mean" (the default, agent.act.reduction) every sum is turned into
a mean over its terms (cloud/learn/losses/README.md); with "sum" they are the paper's literal sums:
  loss_A = mean_p D_C(c^A_{sigma(p)}, a_p)  -  mean_{i<j} D_C(c^A_i, c^A_j)
  loss_T = mean_{i,p} sg(S_C(c^A_i, a_p)) D_C(c^T_i, sg(t_p))  +  mean_p D_C(sg(c^T_{sigma(p)}), t_p)
  (sum: each mean times its number of terms, N valid pairs, k(k-1)/2 prototype pairs, k N.)
Gradient routing: loss_A reaches c^A only (actions are data). The first term of loss_T reaches
c^T only (S_C and t are stopped); the second reaches the world model only, through t (both h_{i+1}
and h_i), never c^T. The hard assignment sigma carries no gradient.
All of it is vectorised over the k prototypes and runs in float32.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from selfdreamer.common.layers import l2_normalize


def transition_pairs(action: torch.Tensor, deter: torch.Tensor, is_first: torch.Tensor, warm_up: int = 0):
    """(B, T, n), (B, T, m), (B, T) -> actions (N, n), transitions (N, m), mask (N,) with
    N = B (T - 1 - warm_up): the pairs i = warm_up..T-2. `warm_up` drops the pairs that start at
    one of a sequence's first `warm_up` steps, whose h comes from the scan's zero initial state,
    not from the episode's history (the learner passes agent.proto.warm_up, as DreamerPro drops
    those steps from its swav and temp losses)."""
    B, T = action.shape[:2]
    assert deter.shape[:2] == (B, T) and is_first.shape == (B, T), (action.shape, deter.shape,
                                                                    is_first.shape)
    assert warm_up >= 0, warm_up
    w = min(int(warm_up), max(T - 1, 0))
    a = action[:, 1 + w:].reshape(-1, action.shape[-1]).float()
    t = (deter[:, 1 + w:] - deter[:, w:-1]).reshape(-1, deter.shape[-1]).float()
    mask = (~is_first[:, 1 + w:].bool()).reshape(-1).float()
    return a, t, mask


REDUCTIONS = ("mean", "sum")


def act_losses(action_protos: torch.Tensor, transition_protos: torch.Tensor, actions: torch.Tensor,
               transitions: torch.Tensor, mask: torch.Tensor, reduction: str = "mean"
               ) -> dict[str, torch.Tensor]:
    """-J_A and -J_T for N pairs; mask (N,) is 1 for a valid pair, 0 to drop it. `reduction`:
    "mean" divides each sum of Eqs. 4 and 6 by its number of terms, "sum" keeps the sums."""
    if reduction not in REDUCTIONS:
        raise ValueError(f"agent.act.reduction: {reduction!r} is not a choice (allowed: {', '.join(REDUCTIONS)})")
    with torch.autocast(actions.device.type, enabled=False):
        k = action_protos.shape[0]
        n_valid = mask.sum().clamp(min=1.0)
        # divisors of the pull, push, t_proto and t_model sums: their term counts, or 1 for "sum"
        mean = reduction == "mean"
        n_pull, n_push = (n_valid, k * (k - 1) / 2) if mean else (1.0, 1.0)
        n_t_proto, n_t_model = (n_valid * k, n_valid) if mean else (1.0, 1.0)
        ca = l2_normalize(action_protos.float())                       # (k, n)
        sim_a = l2_normalize(actions.detach().float()) @ ca.t()        # (N, k) S_C(a_p, c^A_i); actions are data
        assign = sim_a.detach().argmax(-1)                             # Eq. 3 (ties: lowest i)
        one_hot = F.one_hot(assign, k).float() * mask[:, None]         # (N, k) membership in S^A_i

        pull = ((1.0 - sim_a) * one_hot).sum() / n_pull                # mean_p D_C(c^A_sigma(p), a_p)
        if k > 1:
            dist_a = 1.0 - ca @ ca.t()
            push = (dist_a.sum() - dist_a.diagonal().sum()) / 2 / n_push    # mean_{i<j} D_C
        else:
            push = torch.zeros((), device=actions.device)
        loss_a = pull - push

        ct = l2_normalize(transition_protos.float())                   # (k, m)
        t_hat = l2_normalize(transitions.float())                      # (N, m)
        dist_t_proto = 1.0 - t_hat.detach() @ ct.t()                   # D_C(c^T_i, sg(t_p)), (N, k)
        t_proto = (sim_a.detach() * dist_t_proto * mask[:, None]).sum() / n_t_proto
        ct_assigned = one_hot @ ct.detach()                            # sg(c^T_sigma(p)) (zero if masked)
        t_model = ((1.0 - (t_hat * ct_assigned).sum(-1)) * mask).sum() / n_t_model
        loss_t = t_proto + t_model
        # the terms keep their graphs so tests can check each one's gradient routing
        return {"act_action": loss_a, "act_transition": loss_t, "act_pull": pull, "act_push": push,
                "act_t_proto": t_proto, "act_t_model": t_model,
                "act_clusters": (one_hot.sum(0) > 0).sum().float()}


class DualPrototypes(nn.Module):
    def __init__(self, action_dim: int, deter: int, num_prototypes: int):
        super().__init__()
        if num_prototypes < 1:
            raise ValueError(f"agent.act.num_prototypes must be >= 1, got {num_prototypes}")
        self.action = nn.Parameter(torch.randn(num_prototypes, action_dim))     # c^A
        self.transition = nn.Parameter(torch.randn(num_prototypes, deter))      # c^T

    def forward(self, action: torch.Tensor, deter: torch.Tensor, is_first: torch.Tensor,
                reduction: str = "mean", warm_up: int = 0) -> dict[str, torch.Tensor]:
        return act_losses(self.action, self.transition, *transition_pairs(action, deter, is_first, warm_up),
                          reduction=reduction)

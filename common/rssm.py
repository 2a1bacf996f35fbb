"""The recurrent state-space model with Gaussian latents and the layer-norm GRU (reference 2.3, 2.4).

    prior  (img_step): x = act(img_in[s_{t-1}, a_t]); h_t = GRU(x, h_{t-1});
                       (mean, std) = img_dist(act(img_out(h_t)))
    post   (obs_step): (mean, std) = obs_dist(act(obs_out[h_t, e_t]))          posterior "full"
                       mean = obs_dist(act(obs_out(e_t))), std = sg(prior std)  posterior "embed" (TPC)
    std = 2 sigmoid(raw / 2) + min_std; feature = [s_t, h_t].

Step i of a batch holds action[i], the action that LED TO o_i, so obs_step at step i consumes
(state_{i-1}, action[i], embed_i). Where is_first[i] the previous state and action are zeroed,
which is also how every training sequence starts (the reference's zero `initial` state).

State tensors stay float32 under bf16 autocast: LayerNorm runs in float32 and the distribution
statistics are cast, so the recurrence never accumulates in bfloat16; only matmuls run in bf16.
"""
from __future__ import annotations

from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import nn

from .dists import gaussian_std
from .layers import dense, get_act

POSTERIORS = ("full", "embed")


class State(NamedTuple):
    mean: torch.Tensor
    std: torch.Tensor
    stoch: torch.Tensor
    deter: torch.Tensor


def map_state(fn, state: State) -> State:
    return State(*(fn(x) for x in state))


class LayerNormGRUCell(nn.Module):
    """One Dense(3*size) on [x, h], LayerNorm over all 3*size outputs (eps 1e-3, float32), then
    r = sigma(reset), c = tanh(r * cand), u = sigma(update - 1), h' = u * c + (1 - u) * h.

    The reset gate multiplies the candidate pre-activation (not the cuDNN GRU), as in the reference."""

    def __init__(self, inp: int, size: int, update_bias: float = -1.0):
        super().__init__()
        self.layer = dense(inp + size, 3 * size)
        self.norm = nn.LayerNorm(3 * size, eps=1e-3)
        self.update_bias = update_bias
        self.size = size

    def forward(self, x: torch.Tensor, h: torch.Tensor) -> torch.Tensor:
        parts = self.norm(self.layer(torch.cat([x, h], -1)).float())
        reset, cand, update = parts.chunk(3, -1)
        reset = torch.sigmoid(reset)
        cand = torch.tanh(reset * cand)
        update = torch.sigmoid(update + self.update_bias)
        return update * cand + (1.0 - update) * h


class RSSM(nn.Module):
    def __init__(self, embed_dim: int, action_dim: int, deter: int = 200, hidden: int = 200,
                 stoch: int = 32, min_std: float = 0.1, act: str = "elu", posterior: str = "full"):
        super().__init__()
        if posterior not in POSTERIORS:
            raise ValueError(f"model.rssm.posterior: expected one of {POSTERIORS}, got {posterior!r}")
        self.embed_dim, self.action_dim = embed_dim, action_dim
        self.deter, self.hidden, self.stoch = deter, hidden, stoch
        self.min_std, self.posterior = min_std, posterior
        self.act = get_act(act)
        self.img_in = dense(stoch + action_dim, hidden)
        self.gru = LayerNormGRUCell(hidden, deter)
        self.img_out = dense(deter, hidden)
        self.img_dist = dense(hidden, 2 * stoch)
        if posterior == "full":
            self.obs_out = dense(deter + embed_dim, hidden)
            self.obs_dist = dense(hidden, 2 * stoch)
        else:
            self.obs_out = dense(embed_dim, hidden)
            self.obs_dist = dense(hidden, stoch)

    @property
    def feat_dim(self) -> int:
        return self.stoch + self.deter

    def edge_modules(self, prior: bool = False) -> tuple[str, ...]:
        """The submodules that posterior inference (the edge's obs_step) reads; `prior`: also the
        prior head (img_step), which a mask-aware edge uses at masked steps."""
        base = ("img_in", "gru", "obs_out", "obs_dist")
        return base + (("img_out", "img_dist") if prior or self.posterior == "embed" else ())

    def initial(self, batch: int, device=None) -> State:
        z = lambda n: torch.zeros(batch, n, device=device)
        return State(z(self.stoch), z(self.stoch), z(self.stoch), z(self.deter))

    @staticmethod
    def get_feat(state: State) -> torch.Tensor:
        return torch.cat([state.stoch, state.deter], -1)

    # -- pieces. The concat-input Dense layers are applied as a sum of two partial products so that
    # -- the action and embedding parts of a whole sequence can be computed in one matmul.
    def _action_part(self, action: torch.Tensor) -> torch.Tensor:
        return F.linear(action, self.img_in.weight[:, self.stoch:], self.img_in.bias)

    def _embed_part(self, embed: torch.Tensor) -> torch.Tensor:
        if self.posterior == "full":
            return F.linear(embed, self.obs_out.weight[:, self.deter:], self.obs_out.bias)
        return self.obs_out(embed)

    def _recurrent(self, prev_stoch, prev_deter, action_part) -> torch.Tensor:
        x = self.act(F.linear(prev_stoch, self.img_in.weight[:, :self.stoch]) + action_part)
        return self.gru(x, prev_deter)

    def prior_stats(self, deter: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mean, raw = self.img_dist(self.act(self.img_out(deter))).chunk(2, -1)
        return mean.float(), gaussian_std(raw, self.min_std)

    def _post_stats(self, deter, embed_part) -> tuple[torch.Tensor, torch.Tensor]:
        if self.posterior == "full":
            x = self.act(F.linear(deter, self.obs_out.weight[:, :self.deter]) + embed_part)
            mean, raw = self.obs_dist(x).chunk(2, -1)
            return mean.float(), gaussian_std(raw, self.min_std)
        mean = self.obs_dist(self.act(embed_part)).float()
        return mean, self.prior_stats(deter)[1].detach()

    @staticmethod
    def _sample(mean, std, sample: bool, generator: torch.Generator | None = None) -> torch.Tensor:
        """A draw (torch's global RNG, or `generator`: evaluation acts on one of its own), or the mean."""
        if not sample:
            return mean
        noise = torch.randn_like(mean) if generator is None else \
            torch.randn(mean.shape, generator=generator, device=mean.device, dtype=mean.dtype)
        return mean + std * noise

    # -- public steps
    def img_step(self, prev: State, action: torch.Tensor, sample: bool = True,
                 generator: torch.Generator | None = None) -> State:
        deter = self._recurrent(prev.stoch, prev.deter, self._action_part(action))
        mean, std = self.prior_stats(deter)
        return State(mean, std, self._sample(mean, std, sample, generator), deter)

    def obs_step(self, prev: State, action: torch.Tensor, embed: torch.Tensor,
                 sample: bool = True, generator: torch.Generator | None = None) -> State:
        """The posterior after `action` (which led to the observation that gave `embed`)."""
        deter = self._recurrent(prev.stoch, prev.deter, self._action_part(action))
        mean, std = self._post_stats(deter, self._embed_part(embed))
        return State(mean, std, self._sample(mean, std, sample, generator), deter)

    def observe(self, embed: torch.Tensor, action: torch.Tensor, is_first: torch.Tensor,
                state: State | None = None, kept: torch.Tensor | None = None) -> tuple[State, State]:
        """Posterior scan over a batch of sequences (B, T, ...) -> (post, prior), both (B, T, ...).

        `kept` (B, T) bool, given only by a mask-aware learner (agent.mask_aware): where it is
        False (a masked step, its frame padded) the posterior is the prior of that step, mean, std
        and sample, so the padded frame updates nothing; post and prior are then equal there.
        None: every step observes its frame (Algorithm 1 as the paper pads)."""
        B, T = action.shape[:2]
        assert embed.shape[:2] == (B, T) and is_first.shape == (B, T), (embed.shape, action.shape,
                                                                        is_first.shape)
        assert kept is None or kept.shape == (B, T), (kept.shape, (B, T))
        masked = None if kept is None else (~kept.bool()).transpose(0, 1).unsqueeze(-1)   # (T, B, 1)
        keep = (~is_first.bool()).to(action.dtype).unsqueeze(-1)          # (B, T, 1)
        a_part = self._action_part(action * keep).transpose(0, 1).contiguous()
        e_part = self._embed_part(embed).transpose(0, 1).contiguous()
        keep = keep.transpose(0, 1).float()
        prev = self.initial(B, action.device) if state is None else state
        stoch, deter = prev.stoch, prev.deter
        posts = []
        for t in range(T):
            deter = self._recurrent(stoch * keep[t], deter * keep[t], a_part[t])
            mean, std = self._post_stats(deter, e_part[t])
            if masked is not None:                                         # masked: the prior
                p_mean, p_std = self.prior_stats(deter)
                mean, std = torch.where(masked[t], p_mean, mean), torch.where(masked[t], p_std, std)
            stoch = self._sample(mean, std, True)
            posts.append(State(mean, std, stoch, deter))
        post = State(*(torch.stack(xs, 1) for xs in zip(*posts)))
        p_mean, p_std = self.prior_stats(post.deter)                       # batched over B*T
        prior = State(p_mean, p_std, self._sample(p_mean, p_std, True), post.deter)
        if masked is not None:          # the prior at a masked step is the one the scan used, exactly
            where = masked.transpose(0, 1)                                 # (B, T, 1)
            prior = State(*(torch.where(where, q, p) for q, p in zip(post, prior)))
        return post, prior

"""The learner: one world-model update, then one actor-critic update, per call (reference Agent.train).

    learner = Learner(cfg.model, cfg.agent, cfg.train, action_dim, device="cpu", seed=0)   # or Learner.of(cfg, ...)
    metrics = learner.update(batch)        # dict[str, float]
    learner.policy                         # the common Policy; the learner trains it in place

Algorithms (cfg.agent.algo), same sizes and loop:
  selfdreamer  DreamerPro + the action-transition dual prototypes (losses/act.py)
  dreamerpro   two augmented views, EMA target, Sinkhorn prototypes, KL, reward (losses/dreamerpro.py)
  dreamer      conv decoder + reconstruction instead of prototypes, one un-augmented view
  tpc          TPC's posterior (model.rssm.posterior=embed) and tpc/csc/spc losses, no KL, one view

One update, top to bottom (_model_losses, then _update):
  preprocess -> [two views, random shift] -> encoder -> RSSM posterior scan (agent.mask_aware: the
  prior at steps whose batch "kept" is False) -> losses
  -> model gradient -> [zero the prototype gradient while frozen] -> model optimiser -> [EMA]
  -> imagination from the detached posteriors -> actor and critic gradients -> their optimisers
  -> [hard copy of the slow critic every slow_target_update updates]
Every random draw uses the learner's own RNG state (saved in state_dict), so a seeded learner is
deterministic on CPU whatever else the process does with torch's global RNG.

Several learner ranks (`group`, a cloud/ranks.py Group): each rank runs this same update on its
own batch; the three optimisers average their gradients over the ranks before clipping (optim.py),
and update() returns every metric averaged over the ranks, so all ranks step alike and agree on
the metrics (a non-finite loss stops every rank at the same update).
"""
from __future__ import annotations

import contextlib
from typing import Callable, NamedTuple

import numpy as np
import torch
from torch import nn

from selfdreamer.common.config import AgentConfig, Config, ModelConfig, TrainConfig
from selfdreamer.common.dists import diag_gaussian_entropy, unit_normal_nll
from selfdreamer.common.encoder import ConvEncoder, preprocess_image
from selfdreamer.common.heads import MLP
from selfdreamer.common.policy import Policy
from selfdreamer.common.rssm import State, map_state

from .augment import random_shift
from .behavior import behavior_losses, imagine
from .losses import (ConvDecoder, DualPrototypes, PrototypeHead, act_losses, image_loss,
                     kl_balance, proto_losses, tpc_losses)
from .losses.act import transition_pairs
from .optim import Optimizer

VIEWS = ("selfdreamer", "dreamerpro")          # algorithms with two augmented views + prototypes


class ModelPass(NamedTuple):
    """What Learner._model_losses computed (benchmarks/loss_scale.py reads it too)."""
    losses: dict[str, torch.Tensor]
    metrics: dict[str, torch.Tensor]
    post: State
    prior: State
    action: torch.Tensor
    is_first: torch.Tensor


class Learner:
    def __init__(self, model: ModelConfig, agent: AgentConfig, train: TrainConfig, action_dim: int,
                 device: str | torch.device | None = None, seed: int | None = None, group=None):
        """The sections it uses, each as load_config validated it (common/config/validate.py);
        `group`: the learner ranks whose gradients it averages (None: this process alone)."""
        self.model_cfg, self.agent_cfg, self.train_cfg = model, agent, train
        self.group = group if group is not None and group.world > 1 else None
        self.algo = agent.algo
        self.action_dim = int(action_dim)
        self.device = torch.device(device if device is not None else train.device)
        self.amp_enabled = self.device.type == "cuda" and train.precision == "bf16"
        seed = train.seed if seed is None else int(seed)
        self._cpu_rng = torch.Generator().manual_seed(seed).get_state()
        self._cuda_rng = None                 # on CUDA: seeded from `seed` on first use
        self._seed = seed
        self.updates = 0
        self.timer: Callable[[str], contextlib.AbstractContextManager] | None = None
        with self._rng_scope():
            self._build()
        self._compile = bool(train.compile)
        self._observe = self.policy.rssm.observe
        self._imagine = imagine
        if self._compile:
            self._observe = torch.compile(self.policy.rssm.observe, dynamic=False)
            self._imagine = torch.compile(imagine, dynamic=False)

    @classmethod
    def of(cls, cfg: Config, action_dim: int, device: str | torch.device | None = None,
           seed: int | None = None, group=None) -> "Learner":
        return cls(cfg.model, cfg.agent, cfg.train, action_dim, device, seed, group)

    # ------------------------------------------------------------------ construction
    def _cuda_index(self) -> int:
        return self.device.index if self.device.index is not None else torch.cuda.current_device()

    def _build(self) -> None:
        m, a, dev = self.model_cfg, self.agent_cfg, self.device
        self.policy = Policy(m, self.action_dim, mask_aware=a.mask_aware)
        feat, embed = self.policy.rssm.feat_dim, self.policy.encoder.out_dim
        self.reward_head = MLP(feat, 1, m.reward.layers, m.reward.units, m.reward.act)
        self.critic = MLP(feat, 1, m.critic.layers, m.critic.units, m.critic.act)
        self.target_critic = MLP(feat, 1, m.critic.layers, m.critic.units, m.critic.act)
        self.target_critic.requires_grad_(False)
        self.modules: dict[str, nn.Module] = {"policy": self.policy, "reward_head": self.reward_head,
                                              "critic": self.critic, "target_critic": self.target_critic}
        if self.algo in VIEWS:
            e = m.encoder
            self.proto = PrototypeHead(embed, feat, a.proto.num_prototypes, a.proto.dim)
            self.ema_encoder = ConvEncoder(e.depth, tuple(e.kernels), e.act, e.image_size)
            self.ema_encoder.requires_grad_(False)
            self.modules.update(proto=self.proto, ema_encoder=self.ema_encoder)
        if self.algo == "selfdreamer":
            self.act = DualPrototypes(self.action_dim, m.rssm.deter, a.act.num_prototypes)
            self.modules["act"] = self.act
        if self.algo == "dreamer":
            d = m.decoder
            self.decoder = ConvDecoder(feat, d.depth, tuple(d.kernels), d.act)
            if self.decoder.image_size != m.encoder.image_size:
                raise ValueError(f"model.decoder.kernels {d.kernels} produce {self.decoder.image_size}px "
                                 f"images, not {m.encoder.image_size}")
            self.modules["decoder"] = self.decoder
        for module in self.modules.values():
            module.to(dev)

        o = a.optim
        model = [*self.policy.encoder.parameters(), *self.policy.rssm.parameters(),
                 *self.reward_head.parameters()]
        for name in ("proto", "decoder"):
            if name in self.modules:
                model += [p for p in self.modules[name].parameters() if p.requires_grad]
        groups = [{"params": model}]
        if "act" in self.modules:
            groups.append({"params": list(self.act.parameters()), "lr": a.act.lr or o.model_lr})
        self.model_params = [p for g in groups for p in g["params"]]
        reduce = self.group.average_ if self.group is not None else None
        self.model_opt = Optimizer("model", groups, o.model_lr, o.eps, o.clip, o.weight_decay, reduce)
        self.actor_params = list(self.policy.actor.parameters())
        self.actor_opt = Optimizer("actor", self.actor_params, o.actor_lr, o.eps, o.clip, o.weight_decay,
                                   reduce)
        self.critic_params = list(self.critic.parameters())
        self.critic_opt = Optimizer("critic", self.critic_params, o.critic_lr, o.eps, o.clip,
                                    o.weight_decay, reduce)
        self.scales = self._loss_scales()

    def _loss_scales(self) -> dict[str, float]:
        s, a = self.agent_cfg.loss_scales, self.agent_cfg
        scales = {"reward": s.reward}
        if self.algo != "tpc":
            scales["kl"] = s.kl
        if self.algo in VIEWS:
            scales.update(swav=s.swav, temp=s.temp, norm=s.norm)
        if self.algo == "selfdreamer":
            scales.update(act_action=a.act.scale_action, act_transition=a.act.scale_transition)
        if self.algo == "dreamer":
            scales["image"] = s.image
        if self.algo == "tpc":
            scales.update(tpc=a.tpc.scale_tpc, csc=a.tpc.scale_csc, spc=a.tpc.scale_spc)
        return scales

    # ------------------------------------------------------------------ helpers
    @contextlib.contextmanager
    def _rng_scope(self):
        """Run with the learner's own RNG state, then restore the process's."""
        cuda = self.device.type == "cuda"
        with torch.random.fork_rng(devices=[self._cuda_index()] if cuda else [], device_type="cuda"):
            torch.set_rng_state(self._cpu_rng)
            if cuda:
                if self._cuda_rng is None:
                    with torch.cuda.device(self._cuda_index()):
                        torch.cuda.manual_seed(self._seed)
                else:
                    torch.cuda.set_rng_state(self._cuda_rng, self._cuda_index())
            yield
            self._cpu_rng = torch.get_rng_state()
            if cuda:
                self._cuda_rng = torch.cuda.get_rng_state(self._cuda_index())

    def amp(self):
        """Autocast for the networks: bf16 on CUDA when train.precision == 'bf16', else a no-op."""
        return torch.autocast(device_type=self.device.type, dtype=torch.bfloat16,
                              enabled=self.amp_enabled)

    def _section(self, name: str):
        return self.timer(name) if self.timer is not None else contextlib.nullcontext()

    def _to_device(self, batch: dict) -> dict[str, torch.Tensor]:
        def get(key):
            if key not in batch:
                raise KeyError(f"batch: missing {key!r} (has {sorted(batch)})")
            v = batch[key]
            return (v if isinstance(v, torch.Tensor) else torch.from_numpy(np.asarray(v))).to(
                self.device, non_blocking=True)
        image, action, reward, is_first = get("image"), get("action"), get("reward"), get("is_first")
        size = self.model_cfg.encoder.image_size
        if image.dtype != torch.uint8 or image.ndim != 5 or tuple(image.shape[2:]) != (size, size, 3):
            raise ValueError(f"batch image: expected uint8 (B, T, {size}, {size}, 3), got "
                             f"{image.dtype} {tuple(image.shape)}")
        B, T = image.shape[:2]
        if tuple(action.shape) != (B, T, self.action_dim):
            raise ValueError(f"batch action: expected ({B}, {T}, {self.action_dim}), got {tuple(action.shape)}")
        if tuple(reward.shape) != (B, T) or tuple(is_first.shape) != (B, T):
            raise ValueError(f"batch reward/is_first: expected ({B}, {T}), got {tuple(reward.shape)} "
                             f"and {tuple(is_first.shape)}")
        out = {"image": image, "action": action.float(), "reward": reward.float(), "is_first": is_first.bool()}
        if self.agent_cfg.mask_aware:   # which steps hold their own frame (replay: protocol/masking.is_kept)
            if "kept" not in batch:
                raise KeyError(f"batch: missing 'kept' (has {sorted(batch)}), which agent.mask_aware=true "
                               "needs: the replay's batches must say which steps kept their frame")
            kept = get("kept")
            if tuple(kept.shape) != (B, T):
                raise ValueError(f"batch kept: expected ({B}, {T}), got {tuple(kept.shape)}")
            out["kept"] = kept.bool()
        return out

    # ------------------------------------------------------------------ the update
    def update(self, batch: dict) -> dict[str, float]:
        """One world-model update and one actor-critic update; returns every loss and grad norm."""
        data = self._to_device(batch)
        with self._rng_scope():
            metrics = self._update(data)
        names = list(metrics)
        stacked = torch.stack([metrics[k].detach().float().reshape(()) for k in names])
        if self.group is not None:
            self.group.average_([stacked])          # the global batch's losses; equal on every rank
        values = stacked.cpu().tolist()
        out = dict(zip(names, values))
        bad = [k for k in names if k.endswith(("_loss", "_grad_norm")) and not np.isfinite(out[k])]
        if bad:
            raise FloatingPointError(f"non-finite {', '.join(f'{k}={out[k]}' for k in bad)} at update "
                                     f"{self.updates - 1}")
        out["updates"] = float(self.updates)
        return out

    def model_pass(self, batch: dict) -> "ModelPass":
        """The world model's loss terms on `batch`, graphs kept, nothing stepped: for measuring
        what each term does (benchmarks/loss_scale.py). Draws from the learner's RNG."""
        data = self._to_device(batch)
        with self._rng_scope():
            return self._model_losses(data)

    def _model_losses(self, data: dict[str, torch.Tensor]) -> "ModelPass":
        """The world model's forward pass on a batch: every loss term (unscaled), its metrics, the
        posterior and prior states, and the (view-doubled) actions and is_first they came from."""
        cfg, views = self.agent_cfg, self.algo in VIEWS
        policy, rssm = self.policy, self.policy.rssm
        with self._section("preprocess"):
            image = preprocess_image(data["image"])                              # (B, T, 3, H, W)
            action, reward, is_first = data["action"], data["reward"], data["is_first"]
            kept = data.get("kept")                        # only with agent.mask_aware
            if views:   # two independently shifted copies, rows [0, B) and [B, 2B)
                image = random_shift(torch.cat([image, image], 0), cfg.proto.aug_max_delta)
                action, reward, is_first = (torch.cat([x, x], 0) for x in (action, reward, is_first))
                kept = None if kept is None else torch.cat([kept, kept], 0)
        with self._section("encoder"):
            with self.amp():
                embed = policy.encoder(image)
                if views:
                    with torch.no_grad():
                        ema_embed = self.ema_encoder(image)
        with self._section("rssm"):
            with self.amp():
                post, prior = self._observe(embed, action, is_first, kept=kept)
            feat = rssm.get_feat(post)

        losses, metrics = {}, {}
        with self._section("wm_losses"):
            if self.algo != "tpc":
                losses["kl"], kl_value = kl_balance(post, prior, cfg.kl.balance, cfg.kl.free, cfg.kl.free_avg)
                metrics["model_kl"] = kl_value.mean()
            with self.amp():
                reward_pred = self.reward_head(feat)
            losses["reward"] = unit_normal_nll(reward, reward_pred).mean()
            if self.algo == "dreamer":
                with self.amp():
                    losses["image"] = image_loss(self.decoder, feat, image)
            if self.algo == "tpc":
                losses.update(tpc_losses(post.mean, prior.mean, prior.std, cfg.tpc.perturb_std,
                                         cfg.proto.warm_up))
        if views:
            with self._section("proto"):
                p = cfg.proto
                self.proto.normalize_prototypes_()
                losses.update(proto_losses(self.proto, embed, feat, self.proto.target(ema_embed),
                                           p.temperature, p.sinkhorn_eps, p.sinkhorn_iters, p.warm_up))
        if self.algo == "selfdreamer":
            with self._section("act"):
                out = act_losses(self.act.action, self.act.transition,
                                 *transition_pairs(action, post.deter, is_first), reduction=cfg.act.reduction)
                losses["act_action"], losses["act_transition"] = out.pop("act_action"), out.pop("act_transition")
                metrics.update(out)
        return ModelPass(losses, metrics, post, prior, action, is_first)

    def _update(self, data: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        cfg, views = self.agent_cfg, self.algo in VIEWS
        policy, rssm = self.policy, self.policy.rssm
        wm = self._model_losses(data)
        losses, metrics, post, prior = wm.losses, wm.metrics, wm.post, wm.prior
        model_loss = sum(self.scales[k] * v for k, v in losses.items())

        with self._section("wm_backward"):
            self._set_grads(model_loss, self.model_params)
            if views and self.updates < cfg.proto.freeze_iters:
                self.proto.prototypes.grad.zero_()        # frozen prototypes: zero gradient
        with self._section("wm_optimizer"):
            metrics["model_grad_norm"] = self.model_opt.step()
            if views:
                self._ema_update(1.0 if self.updates == 0 else cfg.proto.ema_tau)
            self.model_opt.zero_grad()

        with self._section("behavior"):
            b = cfg.behavior
            start = map_state(lambda x: x.detach().reshape(-1, x.shape[-1]), post)
            with self.amp():
                feats, pi = self._imagine(rssm, policy.actor, start, b.horizon)
            actor_loss, critic_loss, ac_metrics = behavior_losses(
                feats, pi, self.reward_head, self.critic, self.target_critic, b.gamma, b.lam,
                b.actor_ent, b.entropy_samples, self.amp)
            self._set_grads(actor_loss, self.actor_params)
            self._set_grads(critic_loss, self.critic_params)
        with self._section("ac_optimizer"):
            metrics["actor_grad_norm"] = self.actor_opt.step()
            metrics["critic_grad_norm"] = self.critic_opt.step()
            self.actor_opt.zero_grad()
            self.critic_opt.zero_grad()
            if self.updates % b.slow_target_update == 0:
                self._copy_slow_target()
        self.updates += 1

        metrics.update({f"{k}_loss": v for k, v in losses.items()})
        metrics.update(model_loss=model_loss, actor_loss=actor_loss, critic_loss=critic_loss, **ac_metrics)
        metrics["post_ent"] = _entropy(post.std)
        metrics["prior_ent"] = _entropy(prior.std)
        return metrics

    @staticmethod
    def _set_grads(loss: torch.Tensor, params: list[nn.Parameter]) -> None:
        """Gradient of `loss` w.r.t. exactly `params` (nothing accumulates anywhere else)."""
        grads = torch.autograd.grad(loss, params, allow_unused=True)
        for p, g in zip(params, grads):
            p.grad = g

    @torch.no_grad()
    def _ema_update(self, tau: float) -> None:
        """theta_ema <- tau theta + (1 - tau) theta_ema for the encoder and obs_proj only."""
        pairs = [*zip(self.ema_encoder.parameters(), self.policy.encoder.parameters()),
                 *zip(self.proto.ema_obs_proj.parameters(), self.proto.obs_proj.parameters())]
        torch._foreach_lerp_([d for d, _ in pairs], [s for _, s in pairs], tau)

    @torch.no_grad()
    def _copy_slow_target(self) -> None:
        for d, s in zip(self.target_critic.parameters(), self.critic.parameters()):
            d.copy_(s)

    # ------------------------------------------------------------------ state
    def state_dict(self) -> dict:
        """Tensors, numbers and nested dicts only (no pickled objects): models, optimisers, EMA
        and prototypes (inside the modules), counters and the learner's RNG state. A snapshot:
        every tensor is a copy, so later updates do not change it."""
        return _clone({"algo": self.algo, "action_dim": self.action_dim, "updates": self.updates,
                "modules": {k: m.state_dict() for k, m in self.modules.items()},
                "optim": {"model": self.model_opt.state_dict(), "actor": self.actor_opt.state_dict(),
                          "critic": self.critic_opt.state_dict()},
                "rng": {"cpu": self._cpu_rng.clone(),
                        "cuda": self._cuda_rng}})

    def load_state_dict(self, state: dict, rng: bool = True) -> None:
        """`rng=False` keeps this learner's own RNG state (a rank > 0 taking rank 0's weights keeps
        drawing its own noise)."""
        if state.get("algo") != self.algo or state.get("action_dim") != self.action_dim:
            raise ValueError(f"learner state is for algo={state.get('algo')!r} action_dim="
                             f"{state.get('action_dim')}, this learner is algo={self.algo!r} "
                             f"action_dim={self.action_dim}")
        if set(state["modules"]) != set(self.modules):
            raise ValueError(f"learner state modules {sorted(state['modules'])} != {sorted(self.modules)}")
        for k, m in self.modules.items():
            m.load_state_dict(state["modules"][k])
        # copies, so that the caller's dict and this learner never share optimiser moments
        self.model_opt.load_state_dict(_clone(state["optim"]["model"]))
        self.actor_opt.load_state_dict(_clone(state["optim"]["actor"]))
        self.critic_opt.load_state_dict(_clone(state["optim"]["critic"]))
        self.updates = int(state["updates"])
        if not rng:
            return
        self._cpu_rng = state["rng"]["cpu"].clone().cpu()
        cuda = state["rng"].get("cuda")
        self._cuda_rng = cuda.clone().cpu() if (cuda is not None and self.device.type == "cuda") else self._cuda_rng


def _clone(tree):
    if isinstance(tree, torch.Tensor):
        return tree.detach().clone()
    if isinstance(tree, dict):
        return {k: _clone(v) for k, v in tree.items()}
    if isinstance(tree, (list, tuple)):
        return type(tree)(_clone(v) for v in tree)
    return tree


def _entropy(std: torch.Tensor) -> torch.Tensor:
    return diag_gaussian_entropy(std.float()).mean()

"""The learner: one world-model update, then one actor-critic update, per call (reference Agent.train).

    learner = Learner(cfg.model, cfg.agent, cfg.train, action_dim, device="cpu", seed=0)   # or Learner.of(cfg, ...)
    metrics = learner.update(batch)        # dict[str, float]
    learner.policy                         # the common Policy; the learner trains it in place

What differs between algorithms (cfg.agent.algo: selfdreamer, dreamerpro, dreamer, tpc) is one
object, `learner.algorithm` (algos.py): its modules, loss terms, scales and in-place bookkeeping.
Everything else is shared. One update, top to bottom (_update):
  algorithm.before_pass                         (DreamerPro: prototypes normalised in place)
  model step: preprocess -> algorithm.inputs (DreamerPro: two shifted views) -> encoder -> RSSM
     posterior scan (agent.mask_aware: the prior at steps whose batch "kept" is False) -> the
     shared KL and reward terms + algorithm.losses -> their scaled sum -> its gradient
  algorithm.after_backward (the prototype freeze) -> model optimiser -> algorithm.after_model_step (EMA)
  behaviour step: imagination from the detached posteriors -> actor and critic losses -> gradients
  -> actor and critic optimisers -> [hard copy of the slow critic every slow_target_update updates]
The two steps are what train.compile and train.cuda_graphs act on (step.py); the optimisers and
the bookkeeping between them stay eager. The only host synchronisation of an update is the one
transfer of its metrics, stacked into one tensor.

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
from selfdreamer.common.encoder import preprocess_image
from selfdreamer.common.heads import MLP
from selfdreamer.common.policy import Policy
from selfdreamer.common.rssm import State, map_state

from . import batch as batches
from .algos import Forward, make_algorithm
from .behavior import behavior_losses, imagine
from .losses import kl_balance
from .optim import Optimizer
from .step import CudaGraphStep, compile_mode, compile_scan, compile_step


class ModelPass(NamedTuple):
    """What Learner._world_model computed (benchmarks/loss_scale.py reads it too)."""
    losses: dict[str, torch.Tensor]
    metrics: dict[str, torch.Tensor]
    post: State
    prior: State
    action: torch.Tensor
    is_first: torch.Tensor


def _no_section(name: str):
    return contextlib.nullcontext()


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
        self.compile_mode = compile_mode(train.compile)
        self.cuda_graphs = bool(train.cuda_graphs) and self.device.type != "meta"
        if self.cuda_graphs and self.device.type != "cuda":
            raise ValueError(f"train.cuda_graphs: true needs a cuda device, not {self.device}")
        seed = train.seed if seed is None else int(seed)
        self._cpu_rng = torch.Generator().manual_seed(seed).get_state()
        self._cuda_rng = None                 # on CUDA: seeded from `seed` on first use
        self._seed = seed
        self.updates = 0
        self.timer: Callable[[str], contextlib.AbstractContextManager] | None = None
        self._staged = None                   # (host batch, device tensors, copy event) from prefetch()
        self._copy_stream = None
        with self._rng_scope():
            self._build()
        self._wire_steps()

    @classmethod
    def of(cls, cfg: Config, action_dim: int, device: str | torch.device | None = None,
           seed: int | None = None, group=None) -> "Learner":
        return cls(cfg.model, cfg.agent, cfg.train, action_dim, device, seed, group)

    # ------------------------------------------------------------------ construction
    def _cuda_index(self) -> int:
        return self.device.index if self.device.index is not None else torch.cuda.current_device()

    def _build(self) -> None:
        m, a = self.model_cfg, self.agent_cfg
        self.policy = Policy(m, self.action_dim, mask_aware=a.mask_aware)
        feat = self.policy.rssm.feat_dim
        self.reward_head = MLP(feat, 1, m.reward.layers, m.reward.units, m.reward.act)
        self.critic = MLP(feat, 1, m.critic.layers, m.critic.units, m.critic.act)
        self.target_critic = MLP(feat, 1, m.critic.layers, m.critic.units, m.critic.act)
        self.target_critic.requires_grad_(False)
        self.algorithm = make_algorithm(m, a, self.action_dim, self.policy)
        self.modules: dict[str, nn.Module] = {"policy": self.policy, "reward_head": self.reward_head,
                                              "critic": self.critic, "target_critic": self.target_critic,
                                              **self.algorithm.modules}
        for module in self.modules.values():
            module.to(self.device)

        o = a.optim
        model = [*self.policy.encoder.parameters(), *self.policy.rssm.parameters(),
                 *self.reward_head.parameters(), *self.algorithm.model_params()]
        groups = [{"params": model}, *self.algorithm.param_groups(o.model_lr)]
        self.model_params = [p for g in groups for p in g["params"]]
        reduce = self.group.average_ if self.group is not None else None
        self.model_opt = Optimizer("model", groups, o.model_lr, o.eps, o.clip, o.weight_decay, reduce)
        self.actor_params = list(self.policy.actor.parameters())
        self.actor_opt = Optimizer("actor", self.actor_params, o.actor_lr, o.eps, o.clip, o.weight_decay,
                                   reduce)
        self.critic_params = list(self.critic.parameters())
        self.critic_opt = Optimizer("critic", self.critic_params, o.critic_lr, o.eps, o.clip,
                                    o.weight_decay, reduce)
        self.scales = self.algorithm.scales

    def _wire_steps(self) -> None:
        """The two gradient computations as train.compile and train.cuda_graphs ask (step.py)."""
        mode = self.compile_mode
        self._observe, self._imagine = self.policy.rssm.observe, imagine
        self._wm_step, self._ac_step = self._model_grads, self._behavior_grads
        if mode == "scan":
            self._observe, self._imagine = compile_scan(self.policy.rssm.observe), compile_scan(imagine)
        elif mode == "step":
            self._wm_step, self._ac_step = compile_step(self._model_grads), compile_step(self._behavior_grads)
        if self.cuda_graphs:
            pool = torch.cuda.graph_pool_handle()
            self._wm_step = CudaGraphStep(self._wm_step, "model step", pool=pool)
            self._ac_step = CudaGraphStep(self._ac_step, "behaviour step", pool=pool)
        # section timers inside a step only where it runs eagerly, around it otherwise
        whole = mode == "step" or self.cuda_graphs
        self._inner = _no_section if whole else self._section
        self._outer = self._section if whole else _no_section

    def __getattr__(self, name: str):
        """The algorithm's modules by name: learner.proto, .ema_encoder, .act, .decoder."""
        modules = self.__dict__.get("modules", {})
        if name in modules:
            return modules[name]
        raise AttributeError(f"{type(self).__name__} ({self.__dict__.get('algo')}) has no attribute {name!r}")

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
        """Autocast for the networks: bf16 on CUDA when train.precision == 'bf16', else a no-op.
        Its cast-weight cache is off under CUDA graphs (capture requires it)."""
        return torch.autocast(device_type=self.device.type, dtype=torch.bfloat16, enabled=self.amp_enabled,
                              cache_enabled=False if self.cuda_graphs else None)

    def _section(self, name: str):
        return self.timer(name) if self.timer is not None else contextlib.nullcontext()

    def _check(self, batch: dict) -> dict[str, torch.Tensor]:
        return batches.check(batch, self.model_cfg.encoder.image_size, self.action_dim, self.agent_cfg.mask_aware)

    def prefetch(self, batch: dict) -> None:
        """Start moving `batch` to the device now, for the update(batch) that follows (CUDA: from
        pinned memory on a copy stream, overlapping whatever the GPU is running)."""
        host = self._check(batch)
        if self.device.type != "cuda":
            self._staged = (batch, batches.to_device(host, self.device), None)
            return
        if self._copy_stream is None:
            self._copy_stream = torch.cuda.Stream(self.device)
        self._copy_stream.wait_stream(torch.cuda.current_stream(self.device))
        with torch.cuda.stream(self._copy_stream):
            data = batches.to_device(host, self.device)
            event = torch.cuda.Event()
            event.record()
        self._staged = (batch, data, event)

    def _to_device(self, batch: dict) -> dict[str, torch.Tensor]:
        staged, self._staged = self._staged, None
        if staged is None or staged[0] is not batch:
            return batches.to_device(self._check(batch), self.device)
        _, data, event = staged
        if event is not None:                  # made on the copy stream, used on this one
            stream = torch.cuda.current_stream(self.device)
            stream.wait_event(event)
            for t in data.values():
                t.record_stream(stream)
        return data

    # ------------------------------------------------------------------ the update
    def update(self, batch: dict, next_batch: dict | None = None) -> dict[str, float]:
        """One world-model update and one actor-critic update; returns every loss and grad norm.
        `next_batch`: the following update's batch, if known; its transfer to the device starts
        once this update's work is queued (prefetch)."""
        data = self._to_device(batch)
        with self._rng_scope():
            metrics = self._update(data)
        names = list(metrics)
        stacked = torch.stack([_scalar(metrics[k]) for k in names])
        if next_batch is not None:
            try:
                self.prefetch(next_batch)
            except (KeyError, ValueError):
                self._staged = None            # a bad batch is refused by the update it is given to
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

    def model_pass(self, batch: dict) -> ModelPass:
        """The world model's loss terms on `batch`, graphs kept, nothing stepped: for measuring
        what each term does (benchmarks/loss_scale.py). Draws from the learner's RNG."""
        data = self._to_device(batch)
        with self._rng_scope():
            self.algorithm.before_pass(self.updates)
            return self._world_model(data)

    def _world_model(self, data: dict[str, torch.Tensor]) -> ModelPass:
        """The world model's forward pass on a batch: every loss term (unscaled), its metrics, the
        posterior and prior states, and the (view-doubled) actions and is_first they came from."""
        algo, cfg, section = self.algorithm, self.agent_cfg, self._inner
        policy, rssm = self.policy, self.policy.rssm
        with section("preprocess"):
            image = preprocess_image(data["image"])                              # (B, T, 3, H, W)
            image, action, reward, is_first, kept = algo.inputs(
                image, data["action"], data["reward"], data["is_first"], data.get("kept"))
        with section("encoder"), self.amp():
            embed = policy.encoder(image)
        with section("rssm"):
            with self.amp():
                post, prior = self._observe(embed, action, is_first, kept=kept)
            feat = rssm.get_feat(post)

        losses, metrics = {}, {}
        with section("wm_losses"):
            if algo.kl:
                losses["kl"], kl_value = kl_balance(post, prior, cfg.kl.balance, cfg.kl.free, cfg.kl.free_avg)
                metrics["model_kl"] = kl_value.mean()
            with self.amp():
                reward_pred = self.reward_head(feat)
            losses["reward"] = unit_normal_nll(reward, reward_pred).mean()
        more, extra = algo.losses(Forward(image, embed, post, prior, feat, action, is_first), self.amp, section)
        losses.update(more)
        metrics.update(extra)
        return ModelPass(losses, metrics, post, prior, action, is_first)

    def _model_grads(self, data: dict[str, torch.Tensor]):
        """The model step: batch -> (gradients of model_params, detached metrics, start states)."""
        wm = self._world_model(data)
        model_loss = sum(self.scales[k] * v for k, v in wm.losses.items())
        with self._inner("wm_backward"):
            grads = torch.autograd.grad(model_loss, self.model_params, allow_unused=True)
        metrics = {**wm.metrics, **{f"{k}_loss": v for k, v in wm.losses.items()}, "model_loss": model_loss,
                   "post_ent": _entropy(wm.post.std), "prior_ent": _entropy(wm.prior.std)}
        start = map_state(lambda x: x.detach().reshape(-1, x.shape[-1]), wm.post)
        return list(grads), {k: v.detach() for k, v in metrics.items()}, start

    def _behavior_grads(self, start: State):
        """The behaviour step: start states -> (gradients of actor_params + critic_params, metrics)."""
        b = self.agent_cfg.behavior
        with self.amp():
            feats, pi = self._imagine(self.policy.rssm, self.policy.actor, start, b.horizon)
        actor_loss, critic_loss, metrics = behavior_losses(
            feats, pi, self.reward_head, self.critic, self.target_critic, b.gamma, b.lam,
            b.actor_ent, b.entropy_samples, self.amp)
        actor = torch.autograd.grad(actor_loss, self.actor_params, allow_unused=True)
        critic = torch.autograd.grad(critic_loss, self.critic_params, allow_unused=True)
        return [*actor, *critic], {"actor_loss": actor_loss.detach(), "critic_loss": critic_loss.detach(), **metrics}

    def _update(self, data: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        algo, b = self.algorithm, self.agent_cfg.behavior
        algo.before_pass(self.updates)
        with self._outer("wm_step"):
            grads, metrics, start = self._wm_step(data)
        metrics = dict(metrics)                    # a CUDA graph's outputs are its own: add to a copy
        _set_grads(self.model_params, grads)
        algo.after_backward(self.updates)
        with self._section("wm_optimizer"):
            metrics["model_grad_norm"] = self.model_opt.step()
            algo.after_model_step(self.updates)
            self.model_opt.zero_grad()

        with self._section("behavior"):
            grads, ac_metrics = self._ac_step(start)
        _set_grads(self.actor_params + self.critic_params, grads)
        with self._section("ac_optimizer"):
            metrics["actor_grad_norm"] = self.actor_opt.step()
            metrics["critic_grad_norm"] = self.critic_opt.step()
            self.actor_opt.zero_grad()
            self.critic_opt.zero_grad()
            if self.updates % b.slow_target_update == 0:
                self._copy_slow_target()
        self.updates += 1
        metrics.update(ac_metrics)
        return metrics

    @torch.no_grad()
    def _copy_slow_target(self) -> None:
        torch._foreach_copy_(list(self.target_critic.parameters()), list(self.critic.parameters()))

    # ------------------------------------------------------------------ state
    def state_dict(self) -> dict:
        """Tensors, numbers and nested dicts only (no pickled objects): models, optimisers, EMA
        and prototypes (inside the modules), counters and the learner's RNG state. A snapshot:
        every tensor is a copy, so later updates do not change it."""
        return _clone({"algo": self.algo, "action_dim": self.action_dim, "updates": self.updates,
                       "modules": {k: m.state_dict() for k, m in self.modules.items()},
                       "optim": {"model": self.model_opt.state_dict(), "actor": self.actor_opt.state_dict(),
                                 "critic": self.critic_opt.state_dict()},
                       "rng": {"cpu": self._cpu_rng.clone(), "cuda": self._cuda_rng}})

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


def _set_grads(params: list[nn.Parameter], grads) -> None:
    """Each parameter's gradient is exactly the step's (nothing accumulates anywhere else)."""
    for p, g in zip(params, grads, strict=True):
        p.grad = g


def _scalar(x: torch.Tensor) -> torch.Tensor:
    """A metric as a detached float32 0-d tensor (most already are: no op dispatched for them)."""
    if x.ndim == 0 and x.dtype == torch.float32 and not x.requires_grad:
        return x
    return x.detach().float().reshape(())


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

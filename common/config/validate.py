"""Every check of a Config's values, in one place, run once by `load_config`.

A ConfigError's message is `setting: what is wrong (allowed: ...)`, the programs print it after
their name and exit 2. Types and unknown keys are checked while the tree is built (load.py); this
module checks ranges, choices, identifiers, endpoints and the rules that tie settings together.
Whether CUDA is really there is a property of the machine, not of the config: `check_device`.
"""
from __future__ import annotations

import math
import re

from .agent import ALGOS
from .env import MASK_JUDGES, parse_mask_budget
from .errors import ConfigError
from .net import WEIGHT_DELTAS, parse_min_free_bytes, parse_sites
from .schema import Config
from .tasks import check_task
from .train import COMPILE_MODES, parse_replay_capacity

ACTIVATIONS = ("elu", "relu", "tanh", "silu", "none")     # common/layers.py implements exactly these
POSTERIORS = ("full", "embed")
RENDERS = ("faithful", "fast")
PRECISIONS = ("32", "bf16")
DEVICE_RE = re.compile(r"cpu|cuda(:\d+)?")
ENDPOINT_RE = re.compile(r"(tcp|tls|quic|udp|ws|unixsock-stream)/(\[[0-9A-Fa-f:.]+\]|[^/\s:\[\]]+):(\d{1,5})")
MAX_PERIOD = 1000                                          # protocol's EpisodeChunk.period bound

# (key, lowest, highest, lowest is included): every number that has a range
_GE1 = [
    "env.image_size", "env.action_repeat", "env.time_limit", "env.background_max_videos",
    "env.background_max_frames", "model.encoder.depth", "model.decoder.depth", "model.rssm.deter",
    "model.rssm.hidden", "model.rssm.stoch", "model.reward.layers", "model.reward.units",
    "model.critic.layers", "model.critic.units", "model.actor.layers", "model.actor.units",
    "model.actor.mode_samples", "agent.proto.num_prototypes", "agent.proto.dim", "agent.proto.sinkhorn_iters",
    "agent.act.num_prototypes", "agent.behavior.horizon", "agent.behavior.slow_target_update",
    "agent.behavior.entropy_samples", "train.steps", "train.train_every", "train.train_steps", "train.batch",
    "train.eval_eps", "train.log_every", "train.checkpoint_every", "transport.lease_ms",
    "edge.outbox_max_bytes", "edge.chunk_steps", "edge.in_flight", "cloud.publish_every",
    "cloud.max_chunk_bytes", "cloud.ingest_queue", "cloud.prefetch", "cloud.edge_table_size",
    "cloud.keep_checkpoints", "cloud.learners",
]
_GE0 = [
    "train.prefill", "train.pretrain", "train.eval_every", "train.seed", "train.threads",
    "train.eval_seed", "agent.proto.warm_up", "agent.proto.freeze_iters",
    "agent.proto.aug_max_delta", "agent.act.scale_action", "agent.act.scale_transition", "agent.act.lr",
    "agent.kl.free", "agent.tpc.perturb_std", "agent.tpc.scale_tpc", "agent.tpc.scale_csc",
    "agent.tpc.scale_spc", "agent.optim.weight_decay", "agent.loss_scales.swav", "agent.loss_scales.temp",
    "agent.loss_scales.norm", "agent.loss_scales.kl", "agent.loss_scales.reward", "agent.loss_scales.image",
    "agent.behavior.actor_ent", "model.actor.init_std", "agent.optim.model_lr", "agent.optim.actor_lr",
    "agent.optim.critic_lr", "edge.episodes", "edge.deadline_s", "edge.step_hz",
    "edge.max_cloud_lag", "cloud.workers", "cloud.batch_workers", "cloud.train_ratio",
    "cloud.checkpoint_every_s", "cloud.deadline_s", "cloud.edge_max_in_flight",
    "cloud.edge_burst_bytes", "cloud.latest_full_every_s", "cloud.edge_bytes_per_s", "cloud.publish_max_hold",
]
_GT0 = [
    "model.rssm.min_std", "model.actor.min_std", "model.actor.mean_scale", "agent.proto.temperature",
    "agent.proto.sinkhorn_eps", "agent.optim.eps", "agent.optim.clip", "transport.open_timeout_s", "edge.ack_timeout_s",
    "edge.retry_min_s", "edge.retry_max_s", "edge.stats_every_s", "cloud.downlink_budget",
    "cloud.stats_every_s", "cloud.eval_timeout_s", "cloud.learner_timeout_s",
]
_UNIT = ["agent.kl.balance", "agent.behavior.lam"]           # [0, 1]
_UNIT_OPEN = ["agent.proto.ema_tau", "agent.behavior.gamma"]  # (0, 1]


def get(cfg, key: str):
    node = cfg
    for part in key.split("."):
        node = getattr(node, part)
    return node


def _number(key: str, value, low: float, high: float, low_ok: bool = True, high_ok: bool = True) -> None:
    if not math.isfinite(value) or value < low or (value == low and not low_ok) or value > high \
            or (value == high and not high_ok):
        lo = f"{'[' if low_ok else '('}{low:g}"
        hi = "" if high == math.inf else f", {high:g}{']' if high_ok else ')'}"
        what = f">= {low:g}" if high == math.inf and low_ok else (f"> {low:g}" if high == math.inf else f"in {lo}{hi}")
        raise ConfigError(f"{key}: must be {what}, got {value!r}")


def _choice(key: str, value, allowed) -> None:
    if value not in allowed:
        raise ConfigError(f"{key}: {value!r} is not a choice (allowed: {', '.join(map(str, allowed))})")


def check_endpoint(key: str, endpoint: str) -> None:
    """`<protocol>/<host>:<port>`, the one way a Zenoh endpoint is written (e.g. tcp/127.0.0.1:7447)."""
    m = ENDPOINT_RE.fullmatch(endpoint)
    if not m or not 1 <= int(m.group(3)) <= 65535:
        raise ConfigError(f"{key}: {endpoint!r} is not a Zenoh endpoint (allowed: tcp/HOST:PORT, "
                          "tls/HOST:PORT, quic/HOST:PORT; e.g. tcp/127.0.0.1:7447)")


def validate(cfg: Config) -> None:
    from selfdreamer.protocol.keys import check_id
    from selfdreamer.protocol.messages import WEIGHT_DTYPES
    from selfdreamer.protocol.errors import ProtocolError
    from selfdreamer.protocol.masking import check_masking

    for key in _GE1:
        _number(key, get(cfg, key), 1, math.inf)
    for key in _GE0:
        _number(key, get(cfg, key), 0, math.inf)
    for key in _GT0:
        _number(key, get(cfg, key), 0, math.inf, low_ok=False)
    for key in _UNIT:
        _number(key, get(cfg, key), 0, 1)
    for key in _UNIT_OPEN:
        _number(key, get(cfg, key), 0, 1, low_ok=False)
    _number("train.length", cfg.train.length, 2, math.inf)
    _number("env.mask_period", cfg.env.mask_period, 1, MAX_PERIOD)
    _number("edge.nice", cfg.edge.nice, 0, 19)
    try:
        parse_min_free_bytes(cfg.cloud.min_free_bytes)
    except ValueError as exc:
        raise ConfigError(f"cloud.min_free_bytes: {exc} (allowed: auto = the newest checkpoint's size + "
                          "64 MiB, 0 = no watermark, N bytes)") from None
    try:
        parse_sites(cfg.cloud.sites)
    except ValueError as exc:
        raise ConfigError(f"cloud.sites{exc} (allowed: NAME=GLOB entries over edge ids, each name once)") from None
    for i, period in enumerate(cfg.cloud.accept_periods):
        _number(f"cloud.accept_periods[{i}]", period, 1, MAX_PERIOD)
    _number("env.camera", cfg.env.camera, -1, math.inf)
    bounds = cfg.env.return_bounds
    if bounds and (len(bounds) != 2 or not all(math.isfinite(b) for b in bounds) or bounds[0] >= bounds[1]):
        raise ConfigError(f"env.return_bounds: {list(bounds)} is not a range (allowed: [] = auto, or "
                          "[low, high] with finite low < high)")
    share = cfg.train.max_edge_share
    if not (isinstance(share, str) and share.strip().lower() == "auto"):
        try:
            value = float(share)
        except (TypeError, ValueError):
            value = math.nan
        if not (0 < value <= 1):
            raise ConfigError(f"train.max_edge_share: {share!r} is not a share (allowed: auto = min(2 / edges, "
                              "1 / edges + 0.05) with transport.secure, else 1; or a number in (0, 1])")
    rate = str(cfg.cloud.edge_rate).strip().lower()
    if rate not in ("auto", "off"):
        try:
            value = float(rate)
        except ValueError:
            value = math.nan
        if not (math.isfinite(value) and value > 0):
            raise ConfigError(f"cloud.edge_rate: {cfg.cloud.edge_rate!r} is not a rate (allowed: auto = one "
                              "episode a second per edge, off = only cloud.edge_bytes_per_s, or episodes a second > 0)")
    _number("transport.max_message_bytes", cfg.transport.max_message_bytes, 1 << 16, math.inf)
    _number("transport.tx_queue_data", cfg.transport.tx_queue_data, 1, 16)
    largest = largest_chunk_bytes(cfg)
    if cfg.edge.outbox_max_bytes < largest:
        raise ConfigError(f"edge.outbox_max_bytes: {cfg.edge.outbox_max_bytes} is below the largest chunk this edge "
                          f"can write ({largest} bytes: edge.chunk_steps {cfg.edge.chunk_steps} steps with "
                          f"uncompressed {cfg.env.image_size}x{cfg.env.image_size} frames at {_kept_rate(cfg)}) "
                          f"(allowed: >= {largest}); the edge would wait for room forever")
    if cfg.edge.retry_max_s < cfg.edge.retry_min_s:
        raise ConfigError(f"edge.retry_max_s: must be >= edge.retry_min_s ({cfg.edge.retry_min_s}), "
                          f"got {cfg.edge.retry_max_s}")
    for key in ("model.encoder.kernels", "model.decoder.kernels"):
        kernels = get(cfg, key)
        if len(kernels) != 4 or min(kernels) < 1:
            raise ConfigError(f"{key}: expected 4 kernel sizes >= 1, got {list(kernels)}")

    _choice("agent.algo", cfg.agent.algo, ALGOS)
    for part in ("encoder", "decoder", "rssm", "reward", "critic", "actor"):
        _choice(f"model.{part}.act", getattr(cfg.model, part).act, ACTIVATIONS)
    _choice("model.rssm.posterior", cfg.model.rssm.posterior, POSTERIORS)
    if (cfg.agent.algo == "tpc") != (cfg.model.rssm.posterior == "embed"):
        raise ConfigError(f"model.rssm.posterior: {cfg.model.rssm.posterior!r} with agent.algo "
                          f"{cfg.agent.algo!r} (allowed: model.rssm.posterior=embed exactly with agent.algo=tpc, "
                          "TPC's posterior; 'full' otherwise)")
    if cfg.agent.algo in ("selfdreamer", "dreamerpro") and cfg.train.length <= cfg.agent.proto.warm_up:
        raise ConfigError(f"train.length: {cfg.train.length} must exceed agent.proto.warm_up "
                          f"{cfg.agent.proto.warm_up} (the prototype losses drop the first warm_up steps)")
    _choice("env.render", cfg.env.render, RENDERS)
    _choice("train.precision", cfg.train.precision, PRECISIONS)
    _choice("train.compile", cfg.train.compile, COMPILE_MODES)
    if cfg.train.cuda_graphs and not cfg.train.device.startswith("cuda"):
        raise ConfigError(f"train.cuda_graphs: true with train.device {cfg.train.device!r} (allowed: true only "
                          "with a cuda device; CUDA graphs capture GPU work)")
    try:
        parse_replay_capacity(cfg.train.replay_capacity)
    except ValueError as exc:
        raise ConfigError(f"train.replay_capacity: {exc} (allowed: auto, 0 = unlimited, N steps)") from None
    _choice("cloud.weights_dtype", cfg.cloud.weights_dtype, WEIGHT_DTYPES)
    _choice("cloud.weights_delta", cfg.cloud.weights_delta, WEIGHT_DELTAS)
    _number("cloud.weights_quant_tol", cfg.cloud.weights_quant_tol, 0, 1, low_ok=False)
    _number("cloud.weights_lowrank_ratio", cfg.cloud.weights_lowrank_ratio, 0, 1, low_ok=False)
    _number("cloud.weights_history_bytes", cfg.cloud.weights_history_bytes, 0, math.inf)
    if not DEVICE_RE.fullmatch(cfg.train.device):
        raise ConfigError(f"train.device: {cfg.train.device!r} is not a device (allowed: cpu, cuda, cuda:N)")
    _number("cloud.store_wait_s", cfg.cloud.store_wait_s, 0, math.inf)
    if cfg.cloud.learners > 1 and ":" in cfg.train.device:
        raise ConfigError(f"train.device: {cfg.train.device!r} with cloud.learners {cfg.cloud.learners} (allowed: cpu, "
                          "cuda: learner rank r takes cuda:LOCAL_RANK, one GPU each)")
    try:
        check_masking(cfg.env.mask_period, cfg.env.mask_phase)     # the one masking rule
    except ValueError as exc:
        raise ConfigError(f"{exc} (allowed: 0)") from None
    _check_adaptive(cfg)
    if cfg.model.encoder.image_size != cfg.env.image_size:
        raise ConfigError(f"model.encoder.image_size: {cfg.model.encoder.image_size} differs from env.image_size "
                          f"{cfg.env.image_size} (allowed: equal; the encoder reads the env's frames)")
    check_task("env.task", cfg.env.task)

    try:
        check_id("transport.run_id", cfg.transport.run_id)
        if cfg.edge.edge_id:
            check_id("edge.edge_id", cfg.edge.edge_id)
    except ProtocolError as exc:
        raise ConfigError(str(exc)) from None
    check_endpoint("cloud.listen", cfg.cloud.listen)
    check_endpoint("edge.server", cfg.edge.server)
    for key in ("cloud.connect", "transport.listen", "transport.connect"):
        for ep in get(cfg, key):
            check_endpoint(key, ep)

    tls = [n for n in ("tls_root_ca", "tls_certificate", "tls_private_key") if getattr(cfg.transport, n)]
    if cfg.transport.secure and (tls or cfg.transport.tls_mtls):
        raise ConfigError(f"transport.secure: the identity folder replaces transport.tls_*; remove "
                          f"transport.{(tls or ['tls_mtls'])[0]}")


def _check_adaptive(cfg: Config) -> None:
    """env.mask and the adaptive rule's keys (edge/frame_judge.py, edge/mask_budget.py)."""
    from selfdreamer.protocol.masking import MASKS
    from .tasks import task_kind
    env = cfg.env
    _choice("env.mask", env.mask, MASKS)
    _number("env.mask_max_gap", env.mask_max_gap, 1, MAX_PERIOD)       # it travels as the chunk's period
    _number("env.mask_threshold", env.mask_threshold, 0, 255, low_ok=False)
    _choice("env.mask_judge", env.mask_judge, MASK_JUDGES)
    try:
        budget = parse_mask_budget(env.mask_budget)
    except ValueError as exc:
        raise ConfigError(f"env.mask_budget: {exc} (allowed: off, or bytes per env step > 0)") from None
    if env.mask == "period" and budget is not None:
        raise ConfigError(f"env.mask_budget: {env.mask_budget!r} with env.mask 'period' (allowed: off; a budget "
                          "steers the adaptive rule's threshold: set env.mask=adaptive)")
    if env.mask_judge == "low" and task_kind(env.task) != "dmc":
        raise ConfigError(f"env.mask_judge: 'low' with env.task {env.task!r} (allowed: full, auto; only a DMC "
                          "task renders a small judge image, a Gymnasium env renders at its own size)")


def _kept_rate(cfg: Config) -> str:
    return f"P={cfg.env.mask_period}" if cfg.env.mask == "period" else "every step (env.mask adaptive)"


def largest_chunk_bytes(cfg: Config) -> int:
    """An upper bound of one encoded chunk: every kept frame uncompressed (zstd never grows data by
    more than a few bytes per block; env.mask adaptive: every frame), the largest action vector the
    wire allows, and the header."""
    from selfdreamer.protocol.messages import MAX_ACTION_DIM
    steps = cfg.edge.chunk_steps
    period = cfg.env.mask_period if cfg.env.mask == "period" else 1      # adaptive may keep every frame
    frames = -(-steps // period)
    per_step = 4 * (MAX_ACTION_DIM + 2) + 4               # actions, reward, discount, kept index
    return frames * cfg.env.image_size ** 2 * 3 + steps * per_step + (64 << 10)


def check_device(device: str) -> str:
    """The device, if this machine has it; ConfigError otherwise (checked before anything serves)."""
    if device == "cpu":
        return device
    import torch
    if not torch.cuda.is_available():
        build = "a CPU-only build" if torch.version.cuda is None else f"CUDA {torch.version.cuda}, but no GPU is visible"
        raise ConfigError(f"train.device: {device!r} but CUDA is not available here (torch {torch.__version__}, "
                          f"{build}) (allowed: cpu)")
    index = int(device.split(":")[1]) if ":" in device else 0
    if index >= torch.cuda.device_count():
        raise ConfigError(f"train.device: {device!r} but this machine has {torch.cuda.device_count()} GPU(s) "
                          f"(allowed: cpu, cuda:0..cuda:{torch.cuda.device_count() - 1})")
    return device

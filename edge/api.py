"""The edge as a Python object, for a robot's own program (selfdreamer-edge is a thin layer over it).

    from selfdreamer.edge import Edge
    with Edge(server="tcp/cloud:7447", task="gym:InvertedPendulum-v5", mask_period=2, preset="small") as edge:
        edge.run(episodes=10)            # the exit status of selfdreamer-edge: 0 = all acknowledged
    with Edge(server=..., env=my_env, task="myrobot:make_env") as edge:
        for step in edge.steps():        # the caller owns the loop: edge/frame_masking.py's Step, reset first
            ...

Keyword arguments are the CLI's flags (`server`, `task`, `mask_period`, `edge_id`, `seed`, `outbox`,
`run_id`, `secure`, `preset`, `config` = a YAML file) plus `overrides` (`["edge.chunk_steps=100"]`,
as --set) and `values` (`{"edge.step_hz": 20}`); or a ready `cfg`. `env`: a Gymnasium env object
made with render_mode="rgb_array" (it stays the caller's to close); `task` then names it on the wire
and must equal the cloud's env.task (default: `gym:<its spec id>` when gymnasium.make made it).
`transport`: a ready TransportAPI (protocol/transport_api.py; in tests protocol/testing.py's fake); by
default the Edge opens a Zenoh peer session to `server` and closes it in `close()`.

The constructor fails before anything is sent: ConfigError / ValueError (one line, naming the
setting) for the config, the identity and the environment (gymnasium missing, an unknown id, no
pixels, a non-Box action space, a factory that raised).
"""
from __future__ import annotations

import contextlib
import re
import socket
import threading
import time
import zlib

from selfdreamer.common.config import ConfigError, load_config, replace_path
from selfdreamer.common.config.cli import EDGE_FLAGS, flag_values
from selfdreamer.common.config.net import check_secure_endpoints, session_kwargs
from selfdreamer.common.config.tasks import GYM_PREFIX, check_task, task_kind
from selfdreamer.protocol import keys
from selfdreamer.protocol.transport_api import TransportAPI

from .process import EdgeProcess


def default_edge_id() -> str:
    host = re.sub(r"[^A-Za-z0-9._-]", "-", socket.gethostname()) or "host"
    return f"edge-{host}"[: keys.MAX_ID_LEN]


def load_edge_identity(cfg):
    """transport.secure: the edge's identity; the edge id is the name in its certificate's common
    name (`<id>@<tag>`, common/identity.py)."""
    from selfdreamer.common.identity import load_identity
    ident = load_identity(cfg.transport.secure)
    if ident.role != "edge":
        raise ValueError(f"transport.secure: {cfg.transport.secure} holds the {ident.role} identity "
                         f"{ident.name!r}; an edge needs DIR/edges/<edge-id>")
    if cfg.edge.edge_id and cfg.edge.edge_id != ident.name:
        raise ValueError(f"edge.edge_id: {cfg.edge.edge_id!r} differs from the certificate's edge id "
                         f"{ident.name!r} ({ident.cert}); leave --edge-id out with --secure")
    check_secure_endpoints("edge.server", [cfg.edge.server])
    return ident


def prepare_config(cfg, seed_auto: bool = False):
    """-> (cfg, identity or None): the edge id filled in (the certificate's, else edge-<hostname>),
    ids checked, and with `seed_auto` train.seed derived from the edge id (replicas of one compose
    service share a command line but not an id)."""
    ident = load_edge_identity(cfg) if cfg.transport.secure else None
    if not cfg.edge.edge_id:
        cfg = replace_path(cfg, "edge.edge_id", ident.name if ident else default_edge_id())
    keys.check_id("edge_id", cfg.edge.edge_id)
    keys.check_id("run_id", cfg.transport.run_id)
    if seed_auto:
        cfg = replace_path(cfg, "train.seed", zlib.crc32(cfg.edge.edge_id.encode()) % (1 << 31))
    return cfg, ident


def task_of_env(env) -> str:
    """`gym:<spec id>` of an env gymnasium.make made; ValueError when the env has no usable id."""
    gym_id = getattr(getattr(env, "spec", None), "id", None)
    if gym_id:
        name = GYM_PREFIX + gym_id
        try:
            check_task("env.task", name)
            return name
        except ConfigError:
            pass
    raise ValueError(f"Edge(env=...): name the task the cloud trains, e.g. task='mypkg.robot:make_env' "
                     f"(the env {type(env).__name__} has no Gymnasium id that could)")


class Edge:
    def __init__(self, server: str | None = None, task: str | None = None, mask_period: int | None = None,
                 preset: str | None = None, *, env=None, edge_id: str | None = None, run_id: str | None = None,
                 seed: int | str | None = None, episodes: int | None = None, outbox: str | None = None,
                 secure: str | None = None, config: str | None = None, overrides=(), values: dict | None = None,
                 cfg=None, transport: TransportAPI | None = None, stop: threading.Event | None = None,
                 torch_threads: int | None = 1):
        if cfg is None:
            if env is not None and task is None:
                task = task_of_env(env)
            flags = dict(server=server, task=task, mask_period=mask_period, edge_id=edge_id, run_id=run_id,
                         episodes=episodes, outbox=outbox, secure=secure, seed=None if seed == "auto" else seed)
            given = {**(values or {}), **flag_values(flags, EDGE_FLAGS)}
            cfg = load_config(preset, file=config, overrides=overrides, values=given)
        elif env is not None and task_kind(cfg.env.task) == "dmc":
            raise ValueError(f"Edge(env=...): cfg.env.task is the DMC task {cfg.env.task!r}; set env.task to "
                             "the name the cloud trains for this env (e.g. mypkg.robot:make_env)")
        self.cfg, self.identity = prepare_config(cfg, seed_auto=seed == "auto")
        self.stop = stop or threading.Event()
        self._stack = contextlib.ExitStack()
        self.env = self._build_env(env)             # before any network: a bad env fails first
        self._stack.callback(self.env.close)
        try:
            net = transport if transport is not None else self._open_transport()
            if torch_threads:
                import torch
                torch.set_num_threads(torch_threads)   # batch-1 inference: more threads only contend
            self.process = EdgeProcess(self.cfg, net, self.stop, identity=self.identity, env=self.env,
                                       envs=self._envs)
            self._stack.callback(self.process.close)
            self.process.start()
            self._stack.callback(self.process.stop_threads)   # before the session closes under them
        except BaseException:
            self._stack.close()
            raise

    def _build_env(self, user_env):
        from .env_factory import make_env, wrap_env
        e = self.cfg.env
        if user_env is None:
            self._envs = lambda seed, eval: make_env(e, seed, eval=eval)
        else:                                       # one env object: evals run between training episodes
            self._envs = lambda seed, eval: wrap_env(user_env, e, seed, eval=eval)
        return self._envs(self.cfg.train.seed, False)

    def _open_transport(self):
        from selfdreamer.protocol.session import SessionSpec
        from selfdreamer.protocol.transport import Transport
        # peer mode without a listener: open() never waits for the router, reconnects on its own
        spec = SessionSpec(mode="peer", connect=(self.cfg.edge.server,),
                           **session_kwargs(self.cfg.transport, self.identity))
        return self._stack.enter_context(Transport.open(spec, self.stop))

    # -- driving it ----------------------------------------------------------------------------
    def run(self, episodes: int | None = None) -> int:
        """Training episodes (default edge.episodes; 0 = until stopped) and, with a number, until
        every chunk is acknowledged. 0 done, 1 deadline or stop first, 3 chunks were rejected."""
        return self.process.run(episodes)

    def steps(self, episodes: int | None = None):
        """Every Step of the training episodes (the policy acts; chunks go up in the background)."""
        return self.process.steps(episodes)

    def wait_acked(self) -> bool:
        """Until every chunk is acknowledged (or the deadline / stop); whether all were."""
        return self.process.wait_acked()

    # -- looking at it -------------------------------------------------------------------------
    @property
    def edge_id(self) -> str:
        return self.cfg.edge.edge_id

    @property
    def policy_version(self) -> int:
        return self.process.weights.current()[1]

    def counters(self) -> dict[str, float]:
        """What EdgeStats carries (steps, episodes, wire_bytes, policy_version, mask_period, ...)."""
        return self.process.counters()

    def summary(self, status: int | None = None) -> dict:
        """selfdreamer-edge --summary's JSON. `saved_episodes` (= counters["episodes"], the rows of
        `episodes`) counts the training episodes whose every chunk is in the outbox or acknowledged;
        `unsaved_episodes` those finished but stopped before that; `stop_reason` is "signal" (stop was
        set), "deadline" or None (not stopped early)."""
        p = self.process
        return {"edge_id": self.edge_id, "status": status, "stop_reason": p.stop_reason,
                "saved_episodes": p.actor.episodes, "unsaved_episodes": p.actor.unsaved_episodes,
                "counters": p.counters(), "returns": p.returns, "episodes": p.episode_log,
                "swaps": p.weights.swap_log, "t_run": p.t_run, "t_end": time.time()}

    def close(self) -> None:
        self.stop.set()
        self._stack.close()

    def __enter__(self) -> "Edge":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


__all__ = ["Edge", "default_edge_id", "load_edge_identity", "prepare_config"]

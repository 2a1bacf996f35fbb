"""`selfdreamer-edge`: one edge device of Algorithm 1, talking to the cloud over Zenoh.

    selfdreamer-edge --server tcp/HOST:PORT [--task cheetah_run] [--mask-period 2] [--edge-id ID]
                     [--seed S] [--episodes N] [--outbox DIR] [--background DIR] [--preset P]
                     [--config FILE] [--set key=value ...] [--run-id ID] [--deadline S]
                     [--summary FILE] [--secure DIR/edges/<edge-id>]

The model architecture comes from the same --preset/--config/--set as the cloud's: the edge
builds its Policy from it and checks every weights message's fingerprint against its own, so a
mismatch is refused with an error that names both fingerprints (no silent misbehaviour).

Zenoh: a peer session without a listener, connected to --server (a router: the cloud's embedded one
or a stand-alone deploy/router.py). It opens at once even when the router is down and reconnects by
itself; chunks wait in the outbox meanwhile. Useful settings (--set): edge.step_hz (keep a real
device's control rate), edge.max_cloud_lag (pause between episodes while the learner owes more
updates than this, keeping the train ratio in wall-clock time), edge.in_flight, edge.chunk_steps,
edge.outbox_max_bytes (back-pressure bound), edge.stats_every_s.

--secure DIR/edges/<edge-id> (a folder made by `selfdreamer-secure`): mTLS with the edge's
certificate, whose common name is the edge id (a different --edge-id is refused), a tls/ or quic/
--server, and only weights signed by the cloud's key (DIR/.../weights-verify.pem) with versions
above the last accepted one (kept in <outbox>/weights-version.json) are acted on.

Exit status: 0 when done (with --episodes N: all N training episodes acknowledged), 1 when the
deadline passed or a signal stopped it first (the reason is printed), 2 for a usage or config error,
3 when chunks were rejected by the cloud (they are in <outbox>/quarantine).
"""
from __future__ import annotations

import argparse
import json
import logging
import os
import queue
import re
import signal
import socket
import sys
import tempfile
import threading
import time
import zlib

import numpy as np

from selfdreamer.common.config import ConfigError, cli
from selfdreamer.common.config.net import check_secure_endpoints, session_kwargs
from selfdreamer.protocol import EdgeStats, EvalRequest, EvalResult, ProtocolError, decode, encode, keys
from selfdreamer.protocol.session import SessionSpec, TransportError

log = logging.getLogger("selfdreamer.edge")

MAX_RETURN_ROWS = 50                   # EdgeStats.returns keeps the latest rows (the cloud dedupes)


def parse_args(argv=None) -> argparse.Namespace:
    ap = cli.parser("selfdreamer-edge", __doc__.split("\n\n")[0])
    ap.add_argument("--server", "--connect", dest="server", metavar="ENDPOINT",
                    help="the router to connect to (edge.server; default: tcp/127.0.0.1:7447); "
                         "--connect is the same")
    ap.add_argument("--task", help="DMC task (env.task; default: cheetah_run); must match the cloud's")
    ap.add_argument("--mask-period", type=int, metavar="P", help="keep every P-th frame (env.mask_period; default: 2)")
    ap.add_argument("--edge-id", help="unique id of this edge (default: edge-<hostname>, or the --secure certificate's)")
    ap.add_argument("--seed", type=_seed, help="environment and exploration seed, or 'auto' for one derived "
                    "from the edge id, so that replicas differ (default: train.seed)")
    ap.add_argument("--episodes", type=int, help="run N training episodes, exit once all are acknowledged")
    ap.add_argument("--outbox", help="outbox folder (default: <tmp>/selfdreamer-outbox-<run>-<edge>)")
    ap.add_argument("--background", help="natural-background videos folder (turns them on)")
    ap.add_argument("--deadline", type=float, help="give up after this many seconds (edge.deadline_s)")
    ap.add_argument("--summary", help="write the final counters here as JSON")
    ap.add_argument("--secure", metavar="DIR", help="this edge's identity folder from `selfdreamer-secure` "
                    "(DIR/edges/<edge-id>): mTLS, edge id from the certificate, signed weights only")
    cli.add_config_args(ap)
    return ap.parse_args(argv)


def _seed(text: str):
    if text == "auto":
        return text
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer or 'auto', got {text!r}") from None


def build_config(args):
    values = {"env.task": args.task, "env.mask_period": args.mask_period, "edge.edge_id": args.edge_id,
              "edge.server": args.server, "edge.episodes": args.episodes, "edge.outbox": args.outbox,
              "train.seed": None if args.seed == "auto" else args.seed, "edge.deadline_s": args.deadline,
              "transport.secure": args.secure}
    if args.background:
        values.update({"env.natural_background": True, "env.background_dir": args.background})
    return cli.config_from_args(args, values)


def load_edge_identity(cfg):
    """--secure: the edge's identity; its certificate's common name is the edge id."""
    from selfdreamer.common.identity import load_identity
    ident = load_identity(cfg.transport.secure)
    if ident.role != "edge":
        raise ValueError(f"transport.secure: {cfg.transport.secure} holds the {ident.role} identity "
                         f"{ident.name!r}; an edge needs DIR/edges/<edge-id>")
    if cfg.edge.edge_id and cfg.edge.edge_id != ident.name:
        raise ValueError(f"edge.edge_id: {cfg.edge.edge_id!r} differs from the certificate's common name "
                         f"{ident.name!r} ({ident.cert}); leave --edge-id out with --secure")
    check_secure_endpoints("edge.server", [cfg.edge.server])
    return ident


def default_edge_id() -> str:
    host = re.sub(r"[^A-Za-z0-9._-]", "-", socket.gethostname()) or "host"
    return f"edge-{host}"[: keys.MAX_ID_LEN]


class EdgeProcess:
    """The edge's parts wired together; `run()` returns the exit status."""

    def __init__(self, cfg, net, stop: threading.Event, identity=None):
        from selfdreamer.common.policy import Policy
        from selfdreamer.common.weights import fingerprint
        from .actor import Actor, item_ids
        from .env import MaskedEnv
        from .episode import EpisodeMeta
        from .outbox import Outbox
        from .uplink import Uplink
        from .weights import WeightsReceiver

        self.cfg, self.net, self.stop = cfg, net, stop
        e = cfg.edge
        self.run_id, self.edge_id = cfg.transport.run_id, e.edge_id
        self.t0 = time.monotonic()
        self.deadline = self.t0 + e.deadline_s if e.deadline_s > 0 else float("inf")
        outdir = e.outbox or os.path.join(tempfile.gettempdir(), f"selfdreamer-outbox-{self.run_id}-{self.edge_id}")
        self.outbox = Outbox(outdir, e.outbox_max_bytes)
        self.env = MaskedEnv(cfg.env, seed=cfg.train.seed)
        # eval episodes: a fresh env per request with fixed seeds (as the single-process loop), distinct per edge
        self._make_eval_env = lambda: MaskedEnv(cfg.env, seed=cfg.train.eval_seed + zlib.crc32(self.edge_id.encode())
                                                % 1_000_003, eval=True)
        action_dim = self.env.action_dim
        fp = fingerprint(cfg.model, action_dim)
        verifier = state_file = None
        if identity is not None:                          # --secure: signed weights, versions only go up
            from selfdreamer.protocol.signing import Verifier, load_verify_key
            verifier = Verifier(load_verify_key(identity.verify_key))
            state_file = os.path.join(outdir, "weights-version.json")
        self.weights = WeightsReceiver(net, self.run_id, lambda: Policy(cfg.model, action_dim).eval(), fp,
                                       stale_after_s=max(2.0, 3 * cfg.cloud.stats_every_s),
                                       verifier=verifier, state_file=state_file)
        meta = EpisodeMeta(self.run_id, self.edge_id, self.env.task, self.env.period, self.env.phase)
        self.actor = Actor(self.env, self.weights, self.outbox, meta, e.chunk_steps, seed=cfg.train.seed,
                           step_hz=e.step_hz)
        self.uplink = Uplink(net, self.outbox, keys.ingest(self.run_id, self.edge_id), in_flight=e.in_flight,
                             timeout=e.ack_timeout_s, retry_min=e.retry_min_s, retry_max=e.retry_max_s,
                             item_ids=item_ids, seed=cfg.train.seed)
        self.returns: list[list] = []   # [env_step: int, return: float, policy_version: int, eval: 0/1]
        self.t_run = 0.0                                  # wall clock when the control loop began
        self.episode_log: list[list] = []            # [episode_id, return, policy_version, steps, chunks]
        self._evals: queue.Queue = queue.Queue(16)
        self._last_eval_id = -1
        self.bad_messages = 0
        self.learner_wait_s = 0.0
        self._mismatch_told = -1e9
        log.info("edge %s: task %s, P=%d, run %s, server %s, outbox %s (%d chunks waiting), fingerprint %s",
                 self.edge_id, self.env.task, self.env.period, self.run_id, e.server, outdir,
                 self.outbox.depth(), fp)

    # -- network wiring ------------------------------------------------------------------------
    def start(self) -> None:
        self.net.token(keys.alive(self.run_id, self.edge_id))
        self.uplink.start()
        self.weights.start()
        self.net.subscribe(keys.eval_request(self.run_id), self._on_eval_request, queue_size=16)
        threading.Thread(target=self._stats_loop, name="edge-stats", daemon=True).start()

    def _on_eval_request(self, msg) -> None:
        try:
            req = decode(msg.payload, expect=EvalRequest)
        except ProtocolError as exc:
            self.bad_messages += 1
            log.warning("ignoring a malformed eval request: %s", exc)
            return
        if req.run_id != self.run_id or req.request_id <= self._last_eval_id:
            return                                    # repeated announcements of one request
        self._last_eval_id = req.request_id
        try:
            self._evals.put_nowait(req)
        except queue.Full:
            log.warning("eval request %d dropped: %d requests already waiting", req.request_id, self._evals.qsize())

    def counters(self) -> dict[str, float]:
        a, up = self.actor, self.uplink.stats.snapshot()
        out = {"steps": a.steps, "env_steps": a.env_steps, "episodes": a.episodes,
               "eval_episodes": a.eval_episodes, **a.bandwidth.as_counters(),
               "sent_bytes": up["sent_bytes"], "acked_bytes": up["acked_bytes"], "acked": up["acked"],
               "duplicates": up["duplicates"], "rejected": up["rejected"], "retries": up["retries"],
               "outbox_depth": self.outbox.depth(), "outbox_bytes": self.outbox.bytes(),
               "quarantined": self.outbox.quarantined, "backpressure_s": self.outbox.waited_s,
               "act_s": a.act_s, "env_s": a.env_s, "uptime_s": time.monotonic() - self.t0,
               "bad_messages": self.bad_messages, "learner_wait_s": self.learner_wait_s,
               "architecture_mismatch": 1.0 if self.weights.mismatch else 0.0}
        out.update(self.weights.snapshot())             # weights_bytes, policy_version, swaps, ...
        net = self.net.counters.snapshot()
        out["net_bytes_out"], out["net_bytes_in"] = net["bytes_out"], net["bytes_in"]
        return {k: float(v) for k, v in out.items()}

    def _stats_loop(self) -> None:
        key = keys.edge_stats(self.run_id, self.edge_id)
        while not self.stop.wait(self.cfg.edge.stats_every_s):
            self.publish_stats(key)

    def publish_stats(self, key=None) -> None:
        key = key or keys.edge_stats(self.run_id, self.edge_id)
        msg = EdgeStats(run_id=self.run_id, edge_id=self.edge_id, time=time.time(),
                        counters=self.counters(), returns=self.returns[-MAX_RETURN_ROWS:])
        try:
            self.net.put(key, encode(msg))
        except Exception as exc:                        # statistics are best effort
            log.debug("stats not sent: %s", exc)

    # -- the loop ------------------------------------------------------------------------------
    def _run_eval(self, req: EvalRequest) -> None:
        from .actor import Actor
        from .episode import EpisodeMeta
        rets, versions = [], []
        with self._make_eval_env() as env:
            meta = EpisodeMeta(self.run_id, self.edge_id, env.task, env.period, env.phase)
            actor = Actor(env, self.weights, None, meta, self.cfg.edge.chunk_steps, seed=req.request_id,
                          step_hz=self.cfg.edge.step_hz)
            for _ in range(req.episodes):
                if self._out_of_time():
                    return
                res = actor.run_episode(self.stop, eval=True)
                if res is None:
                    return
                rets.append(res.ret)
                versions.append(res.policy_version)
                self.actor.eval_episodes += 1
        version = min(versions) if versions else -1
        for r in rets:
            self.returns.append([int(req.env_step), float(r), int(version), 1])
        result = EvalResult(run_id=self.run_id, edge_id=self.edge_id, request_id=req.request_id,
                            policy_version=version, env_step=req.env_step,
                            returns=np.asarray(rets, np.float32))
        self.net.put(keys.eval_result(self.run_id, self.edge_id), encode(result), block=True)
        log.info("eval %d: %d episodes with policy v%d, mean return %.1f", req.request_id, len(rets),
                 version, sum(rets) / max(1, len(rets)))

    def _wait_for_learner(self) -> None:
        """edge.max_cloud_lag: keep the train ratio in wall-clock terms, like the single-process loop,
        by not collecting while the learner owes many updates. Stale or missing stats never block."""
        limit = self.cfg.edge.max_cloud_lag
        told, t0 = False, time.monotonic()
        while limit > 0 and not self._out_of_time():
            lag, heard = self.weights.cloud_lag
            if lag <= limit or time.monotonic() - heard > 10.0:
                break
            if not told:
                log.info("learner owes %d updates (> edge.max_cloud_lag %d): pausing the environment", lag, limit)
                told = True
            self.stop.wait(0.1)
        if told:
            self.learner_wait_s += time.monotonic() - t0

    def _mismatched(self) -> bool:
        """The cloud trains another architecture: collecting with a random policy would only feed it
        off-policy data it cannot use well, so stop until matching weights arrive, and say why."""
        why = self.weights.mismatch
        if why is None:
            return False
        now = time.monotonic()
        if now - self._mismatch_told > 30.0:
            self._mismatch_told = now
            log.error("not collecting training data: %s", why)
        self.stop.wait(0.5)
        return True

    def _out_of_time(self) -> bool:
        return self.stop.is_set() or time.monotonic() > self.deadline

    def run(self) -> int:
        self.t_run = time.time()
        target = self.cfg.edge.episodes
        while not self._out_of_time() and (target <= 0 or self.actor.episodes < target):
            try:
                req = self._evals.get_nowait()
            except queue.Empty:
                req = None
            if req is not None:
                self._run_eval(req)
                continue
            if self._mismatched():
                continue
            self._wait_for_learner()
            res = self.actor.run_episode(self.stop)
            if res is None:
                break
            self.returns.append([int(self.actor.env_steps), float(res.ret), int(res.policy_version), 0])
            self.episode_log.append([res.episode_id, res.ret, res.policy_version, res.steps, res.chunks])
            log.info("episode %d: %s return %.1f, policy v%d, %d chunks, %d wire bytes, outbox %d",
                     self.actor.episodes, res.episode_id, res.ret, res.policy_version, res.chunks,
                     res.bytes.wire, self.outbox.depth())
        if target <= 0:
            return 0 if not self.outbox.quarantined else 3
        return self._finish(target)

    def _finish(self, target: int) -> int:
        """With --episodes: wait for every chunk to be acknowledged (serving eval requests)."""
        while self.outbox.depth() and not self._out_of_time():
            try:
                self._run_eval(self._evals.get(timeout=0.2))
            except queue.Empty:
                pass
        self.publish_stats()
        if self.actor.episodes < target:
            print(f"selfdreamer-edge: stopped after {self.actor.episodes} of {target} episodes "
                  f"({'signal' if self.stop.is_set() else 'deadline'})", file=sys.stderr)
            return 1
        if self.outbox.depth():
            print(f"selfdreamer-edge: deadline passed with {self.outbox.depth()} chunk(s) not acknowledged "
                  f"(they stay in {self.outbox.root} and are sent on the next start)", file=sys.stderr)
            return 1
        if self.outbox.quarantined:
            print(f"selfdreamer-edge: {self.outbox.quarantined} chunk(s) rejected by the cloud; see "
                  f"{self.outbox.quarantine_dir}", file=sys.stderr)
            return 3
        return 0

    def stop_threads(self) -> None:
        self.uplink.stop()
        self.weights.stop()

    def close(self) -> None:
        self.stop.set()
        self.stop_threads()
        self.outbox.close()
        self.env.close()


def main(argv=None) -> int:
    args = parse_args(argv)
    cli.setup_logging(args.log_level)
    try:
        cfg = build_config(args)
        ident = load_edge_identity(cfg) if cfg.transport.secure else None
        if not cfg.edge.edge_id:
            from selfdreamer.common.config import replace_path
            cfg = replace_path(cfg, "edge.edge_id", ident.name if ident else default_edge_id())
        keys.check_id("edge_id", cfg.edge.edge_id)
        keys.check_id("run_id", cfg.transport.run_id)
        if args.seed == "auto":   # replicas of one compose service share a command line but not an id
            from selfdreamer.common.config import replace_path
            cfg = replace_path(cfg, "train.seed", zlib.crc32(cfg.edge.edge_id.encode()) % (1 << 31))
        # peer mode without a listener: open() never waits for the router, reconnects on its own
        spec = SessionSpec(mode="peer", connect=(cfg.edge.server,), **session_kwargs(cfg.transport, ident))
    except (ConfigError, ProtocolError, ValueError, TransportError, OSError) as exc:
        return cli.fail("selfdreamer-edge", exc)
    from selfdreamer.protocol.transport import Transport
    import torch
    torch.set_num_threads(1)       # batch-1 inference: more threads only contend (6x slower on 2 cores)

    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    status, edge = 1, None
    try:
        with Transport.open(spec, stop) as net:
            edge = EdgeProcess(cfg, net, stop, identity=ident)
            try:
                edge.start()
                status = edge.run()
            finally:
                edge.stop_threads()          # before the session closes under them
            if stop.is_set() and status == 0 and cfg.edge.episodes > 0:
                status = 1
    except Exception as exc:
        log.exception("edge failed")
        print(f"selfdreamer-edge: {type(exc).__name__}: {exc}", file=sys.stderr)
        status = 2 if isinstance(exc, (ValueError, OSError)) and edge is None else 1
    finally:
        if edge is not None:
            if args.summary:
                _write_json(args.summary, {"edge_id": cfg.edge.edge_id, "status": status,
                                           "counters": edge.counters(), "returns": edge.returns,
                                           "episodes": edge.episode_log,
                                           "swaps": edge.weights.swap_log, "t_run": edge.t_run,
                                           "t_end": time.time()})
            edge.close()
    return status


def _write_json(path: str, obj) -> None:
    tmp = f"{path}.tmp"
    with open(tmp, "w") as fh:
        json.dump(obj, fh)
    os.replace(tmp, path)


if __name__ == "__main__":
    raise SystemExit(main())

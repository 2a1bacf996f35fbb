"""One edge of Algorithm 1, its parts wired together: env, actor, outbox, uplink, weights, evals.

    proc = EdgeProcess(cfg, net, stop, env=env)   # net: a TransportAPI (zenoh, or the test fake)
    proc.start()                                  # token, uplink, weights, eval requests, stats
    status = proc.run(episodes=10)                # the exit status (0, 1, 3), as selfdreamer-edge's
    proc.stop_reason                              # "signal" (stop was set), "deadline" or None
    for step in proc.steps(): ...                 # or: the caller owns the loop
    proc.close()

`edge/api.py` (the `Edge` class) builds one from keyword arguments and owns its transport;
`edge/cli.py` (selfdreamer-edge) is a thin layer over that.
"""
from __future__ import annotations

import logging
import os
import queue
import sys
import threading
import time
import zlib

import numpy as np

from selfdreamer.protocol import EdgeStats, EvalRequest, EvalResult, ProtocolError, decode, encode, keys
from selfdreamer.protocol.transport_api import TransportAPI

log = logging.getLogger("selfdreamer.edge")

MAX_RETURN_ROWS = 50                   # EdgeStats.returns keeps the latest rows (the cloud dedupes)
# edge.max_cloud_lag: before the lag check that starts an episode, the edge waits (this long at most)
# until the cloud's statistics count its last episode (policy_steps >= what they said when it started
# + its steps): EdgeProcess._wait_until_counted
COUNTED_WAIT_S = 15.0


def eval_seed(cfg, edge_id: str, request_id: int) -> int:
    """The eval env's seed for one evaluation: fresh episodes at every evaluation, distinct per
    edge, and the same again for the same train.eval_seed, edge id and request id (or, in the
    single-process loop, the env step the evaluation ran at)."""
    key = [int(cfg.train.eval_seed), zlib.crc32(edge_id.encode()), int(request_id)]
    return int(np.random.SeedSequence(key).generate_state(1)[0])


class EdgeProcess:
    """The edge's parts wired together; `run()` returns the exit status.

    `env`: the training env (default: make_env(cfg.env, cfg.train.seed)); `envs(seed, eval)` makes
    an eval episode's env (default: make_env), closed after each evaluation."""

    def __init__(self, cfg, net: TransportAPI, stop: threading.Event, identity=None, env=None, envs=None):
        from selfdreamer.common.policy import Policy
        from selfdreamer.common.weights import fingerprint
        from .actor import Actor, item_ids
        from .env_factory import make_env
        from .episode import EpisodeMeta
        from .outbox import Outbox, default_root as default_outbox, legacy_default_root
        from .uplink import Uplink
        from .weights import WeightsReceiver

        self.cfg, self.net, self.stop = cfg, net, stop
        e = cfg.edge
        self.run_id, self.edge_id = cfg.transport.run_id, e.edge_id
        self.t0 = time.monotonic()
        self.deadline = self.t0 + e.deadline_s if e.deadline_s > 0 else float("inf")
        outdir = e.outbox or default_outbox(self.run_id, self.edge_id)
        envs = envs or (lambda seed, eval: make_env(cfg.env, seed, eval=eval))
        self._owns_env = env is None                    # an env handed in stays its owner's to close
        self.env = env if env is not None else envs(cfg.train.seed, False)
        self.outbox = Outbox(outdir, e.outbox_max_bytes)
        old = legacy_default_root(self.run_id, self.edge_id)
        if not e.outbox and os.path.isdir(old) and any(n.endswith(".chunk") for n in os.listdir(old)):
            log.warning("%s (the outbox of earlier versions) still holds chunks; this edge uses %s: move them "
                        "there, or pass --outbox %s to send them", old, outdir, old)
        # eval episodes: a fresh env per request, seeded by (train.eval_seed, edge, request)
        self._make_eval_env = lambda request_id: envs(eval_seed(cfg, self.edge_id, request_id), True)
        action_dim = self.env.action_dim
        fp = fingerprint(cfg.model, action_dim, cfg.agent.mask_aware)
        verifier = state_file = None
        if identity is not None:                          # --secure: signed weights, versions only go up
            from selfdreamer.common.revocation import Watch
            from selfdreamer.protocol.signing import Verifier, load_verify_key
            key = load_verify_key(identity.verify_key)
            # a weights key revoked in the folder's revoked.json is refused from then on, no restart needed
            verifier = Verifier(key, distrusted=Watch(identity.revocations).weights_key_check(key))
            state_file = os.path.join(outdir, "weights-version.json")
        self.weights = WeightsReceiver(net, self.run_id, lambda: Policy(cfg.model, action_dim, cfg.agent.mask_aware).eval(), fp,
                                       stale_after_s=max(2.0, 3 * cfg.cloud.stats_every_s),
                                       verifier=verifier, state_file=state_file, edge_id=self.edge_id)
        meta = EpisodeMeta(self.run_id, self.edge_id, self.env.task, self.env.period, self.env.phase)
        self.actor = Actor(self.env, self.weights, self.outbox, meta, e.chunk_steps, seed=cfg.train.seed,
                           step_hz=e.step_hz, disk_retry_s=(e.retry_min_s, e.retry_max_s))
        self.uplink = Uplink(net, self.outbox, keys.ingest(self.run_id, self.edge_id), in_flight=e.in_flight,
                             timeout=e.ack_timeout_s, retry_min=e.retry_min_s, retry_max=e.retry_max_s,
                             item_ids=item_ids, seed=cfg.train.seed)
        self.returns: list[list] = []   # [env_step: int, return: float, policy_version: int, eval: 0/1]
        self.t_run = 0.0                                  # wall clock when the control loop began
        self.episode_log: list[list] = []            # [episode_id, return, policy_version, steps, chunks]
        # at most one eval waits: a newer request replaces it (a flood of requests cannot keep this
        # edge from collecting training episodes; issue 19)
        self._evals: queue.Queue = queue.Queue(1)
        self.evals_replaced = 0
        self._last_eval_id = -1
        self.bad_messages = 0
        self.learner_wait_s = 0.0
        self._expect_counted: float | None = None   # the cloud's policy_steps once it counts the last episode
        self._mismatch_told = -1e9
        self._told_short = False
        self.stop_reason: str | None = None             # why the loop ended early: "signal" or "deadline"
        log.info("edge %s: task %s, P=%d, run %s, server %s, outbox %s (%d chunks waiting), limit %d bytes, "
                 "fingerprint %s", self.edge_id, self.env.task, self.env.period, self.run_id, e.server, outdir,
                 self.outbox.depth(), self.outbox.max_bytes, fp)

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
            old = self._evals.get_nowait()
        except queue.Empty:
            old = None
        if old is not None:
            self.evals_replaced += 1
            log.warning("eval request %d replaced by the newer %d (one eval waits at most)", old.request_id,
                        req.request_id)
        try:
            self._evals.put_nowait(req)
        except queue.Full:                            # another thread's put in between: keep that one
            log.warning("eval request %d dropped: one request is already waiting", req.request_id)

    def counters(self) -> dict[str, float]:
        a, up = self.actor, self.uplink.stats.counters()
        out = {"steps": a.steps, "env_steps": a.env_steps, "episodes": a.episodes,
               "unsaved_episodes": a.unsaved_episodes, "eval_episodes": a.eval_episodes,
               **a.bandwidth.counters(),
               "sent_bytes": up["sent_bytes"], "acked_bytes": up["acked_bytes"], "acked": up["acked"],
               "duplicates": up["duplicates"], "rejected": up["rejected"], "retries": up["retries"],
               "outbox_depth": self.outbox.depth(), "outbox_bytes": self.outbox.bytes(),
               "quarantined": self.outbox.quarantined, "backpressure_s": self.outbox.waited_s,
               "outbox_limit_bytes": self.outbox.max_bytes, "disk_full_s": a.disk_full_s,
               "disk_full_pauses": a.disk_full_pauses,
               "act_s": a.act_s, "env_s": a.env_s, "uptime_s": time.monotonic() - self.t0,
               "bad_messages": self.bad_messages, "learner_wait_s": self.learner_wait_s,
               "max_cloud_lag": self.cfg.edge.max_cloud_lag,   # the cloud releases paused edges by it
               "architecture_mismatch": 1.0 if self.weights.mismatch else 0.0,
               "mask_period": self.env.period}
        out.update(getattr(self.env, "mask_counters", dict)())   # env.mask adaptive: judged, forced, threshold
        out.update(self.weights.counters())             # weights_bytes, policy_version, swaps, ...
        net = self.net.counters()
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
    def _eval_episodes(self, req: EvalRequest, full: bool, versions: list) -> list[float] | None:
        """The request's episodes on a fresh eval env (seeded per request); `full`: the same
        episodes with every frame kept (P=1). None if stopped or out of time first."""
        from .actor import Actor
        from .episode import EpisodeMeta
        rets = []
        with self._make_eval_env(req.request_id) as env:
            if full:
                env.full_observation()
            meta = EpisodeMeta(self.run_id, self.edge_id, env.task, env.period, env.phase)
            actor = Actor(env, self.weights, None, meta, self.cfg.edge.chunk_steps, seed=req.request_id,
                          step_hz=self.cfg.edge.step_hz,           # acting draws from the eval seed's generator
                          act_seed=eval_seed(self.cfg, self.edge_id, req.request_id))
            for _ in range(req.episodes):
                if self._out_of_time():
                    return None
                res = actor.run_episode(self.stop, eval=True)
                if res is None:
                    return None
                rets.append(res.ret)
                versions.append(res.policy_version)
                self.actor.eval_episodes += 1
        return rets

    def _run_eval(self, req: EvalRequest) -> None:
        versions: list[int] = []
        rets = self._eval_episodes(req, False, versions)
        full = self._eval_episodes(req, True, versions) if rets is not None and req.full else []
        if rets is None or full is None:
            return
        version = min(versions) if versions else -1
        for r in rets:
            self.returns.append([int(req.env_step), float(r), int(version), 1])
        result = EvalResult(run_id=self.run_id, edge_id=self.edge_id, request_id=req.request_id,
                            policy_version=version, env_step=req.env_step,
                            returns=np.asarray(rets, np.float32), returns_full=np.asarray(full, np.float32))
        self.net.put(keys.eval_result(self.run_id, self.edge_id), encode(result), block=True)
        log.info("eval %d: %d episodes with policy v%d, mean return %.1f%s", req.request_id, len(rets),
                 version, sum(rets) / max(1, len(rets)),
                 f" (every frame kept: {sum(full) / len(full):.1f})" if full else "")

    def _wait_for_learner(self) -> None:
        """edge.max_cloud_lag: keep the train ratio in wall-clock terms, like the single-process loop,
        by not collecting while the learner owes many updates. Stale or missing stats never block.
        The lag is read only once it counts this edge's last episode (_wait_until_counted): a lag
        heard before that misses the episode's updates, and the edges would each run several
        episodes ahead of the learner, which then trains for minutes on data of old policies."""
        limit = self.cfg.edge.max_cloud_lag
        told, t0 = False, time.monotonic()
        if limit > 0:
            self._wait_until_counted()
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

    def _wait_until_counted(self) -> None:
        """Until the cloud's statistics count the last training episode: their `policy_steps` (what
        the learner's rate limiter counts) reach what they were when it started plus its policy
        steps; at most COUNTED_WAIT_S, and not at all while no CloudStats came for 10 s (a cloud
        that is away never blocks the edge: the outbox keeps what it collects). Another edge's
        episode counted meanwhile can end the wait early, but then the lag holds that episode's
        updates, so the check that follows still sees the learner behind. Counted in
        `learner_wait_s` with the pause itself."""
        expect, self._expect_counted = self._expect_counted, None
        if expect is None:                                 # no training episode since the last wait
            return
        t0 = time.monotonic()
        while not self._out_of_time() and time.monotonic() - t0 < COUNTED_WAIT_S:
            if self.weights.cloud_steps >= expect or time.monotonic() - self.weights.cloud_lag[1] > 10.0:
                break
            self.stop.wait(0.05)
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

    def _note_stop(self) -> None:
        """Remember why the loop ended early (the first reason), for the final line and the summary."""
        if self.stop_reason is None:
            self.stop_reason = ("signal" if self.stop.is_set() else
                                "deadline" if time.monotonic() > self.deadline else None)

    def _goal(self, episodes: int | None) -> int:
        """The episode count to reach: `episodes` more (default edge.episodes), 0 = no limit."""
        n = self.cfg.edge.episodes if episodes is None else episodes
        return self.actor.episodes + n if n > 0 else 0

    def steps(self, episodes: int | None = None):
        """Yields every Step of the training episodes (each reset step first) while the edge runs
        them: until `episodes` more episodes (default edge.episodes; 0 = no limit) are done, the
        deadline passes or `stop` is set. Eval requests are served between episodes (their steps
        are not yielded). Leaving the loop early drops the episode in progress."""
        return self._steps(self._goal(episodes))

    def _steps(self, target: int):
        if not self.t_run:
            self.t_run = time.time()
        try:
            yield from self._episodes(target)
        finally:
            if target <= 0 or self.actor.episodes < target:
                self._note_stop()

    def _episodes(self, target: int):
        evaluated = False               # a training episode comes between two evals: requests cannot starve it
        while not self._out_of_time() and (target <= 0 or self.actor.episodes < target):
            req = None
            if not evaluated:
                try:
                    req = self._evals.get_nowait()
                except queue.Empty:
                    pass
            if req is not None:
                self._run_eval(req)
                evaluated = True
                continue
            if self._mismatched():
                continue
            self._wait_for_learner()
            counted = self.weights.cloud_steps            # what the cloud counts as this episode starts
            res = yield from self.actor.episode(self.stop)
            if res is None:
                return
            self._expect_counted = max(counted, 0.0) + res.steps   # none heard yet: the cloud counted 0
            evaluated = False
            self.returns.append([int(self.actor.env_steps), float(res.ret), int(res.policy_version), 0])
            self.episode_log.append([res.episode_id, res.ret, res.policy_version, res.steps, res.chunks])
            log.info("episode %d: %s return %.1f, policy v%d, %d chunks, %d wire bytes, outbox %d",
                     self.actor.episodes, res.episode_id, res.ret, res.policy_version, res.chunks,
                     res.bytes.wire, self.outbox.depth())
            self._note_short(res.steps + 1)

    def _note_short(self, steps: int) -> None:
        """Once: the learner samples windows of train.length steps inside one episode, so episodes
        shorter than that (a gym task that terminates early) are stored but never trained on."""
        length = self.cfg.train.length
        if steps < length and not self._told_short:
            self._told_short = True
            log.warning("an episode of %d steps is shorter than train.length %d: the learner trains only "
                        "on episodes of at least %d steps (lower train.length, on the cloud and here, "
                        "or env.action_repeat, if episodes end early)", steps, length, length)

    def run(self, episodes: int | None = None) -> int:
        """steps() to the end; with a number of episodes (default edge.episodes), then wait until
        every chunk is acknowledged. The exit status of selfdreamer-edge (its docstring)."""
        self.t_run = self.t_run or time.time()
        target = self._goal(episodes)
        for _ in self._steps(target):
            pass
        if target <= 0:
            status = 0 if not self.outbox.quarantined else 3
        else:
            status = self._finish(target)
        log.log(logging.WARNING if self.stop_reason else logging.INFO, "edge %s %s", self.edge_id, self.outcome())
        return status

    def outcome(self) -> str:
        """The final line's words: why it stopped and what was saved (counted once every chunk of an
        episode is in the outbox; acknowledged chunks have left it)."""
        a = self.actor
        why = f"stopped ({self.stop_reason})" if self.stop_reason else "done"
        return (f"{why}: {a.episodes} training episode(s) saved (every chunk in the outbox or acknowledged), "
                f"{a.unsaved_episodes} finished but not saved; {self.uplink.stats.counters()['acked']} chunk(s) "
                f"acknowledged, {self.outbox.depth()} waiting in {self.outbox.root}")

    def wait_acked(self) -> bool:
        """Until every chunk in the outbox is acknowledged (serving eval requests), the deadline
        passes or `stop` is set; whether the outbox is empty."""
        while self.outbox.depth() and not self._out_of_time():
            try:
                self._run_eval(self._evals.get(timeout=0.2))
            except queue.Empty:
                pass
        if self.outbox.depth():
            self._note_stop()
        return not self.outbox.depth()

    def _finish(self, target: int) -> int:
        """With a target: wait for every chunk to be acknowledged (serving eval requests)."""
        self.wait_acked()
        self.publish_stats()
        if self.actor.episodes < target:
            self._note_stop()
            print(f"selfdreamer-edge: stopped after {self.actor.episodes} of {target} episodes "
                  f"({self.stop_reason or 'deadline'}): {self.actor.episodes} saved, "
                  f"{self.actor.unsaved_episodes} finished but not saved, {self.outbox.depth()} chunk(s) "
                  f"waiting in {self.outbox.root}", file=sys.stderr)
            return 1
        if self.outbox.depth():
            why = "stopped by a signal" if self.stop_reason == "signal" else "deadline passed"
            print(f"selfdreamer-edge: {why} with {self.outbox.depth()} chunk(s) not acknowledged "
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
        if self._owns_env:
            self.env.close()

"""The metrics.jsonl schema: every field a learner loop writes, what it means, and where it comes from.

    row = stats_row(parts, losses)        # kind "stats": a field for every part the loop has
    row = eval_row(result, env_step, updates)   # kind "eval": one per evaluation
    row = summary_row(summary, env_step, updates)   # kind "summary": the end of a selfdreamer-train run
    METRICS_FIELDS                        # name -> meaning (the README's table, checked by a test)

This is the one place that names a metric. A loop hands `stats_row` its *parts*: each the
`counters()` of one component (PARTS says which), under the part's name, and the row gets every
field whose part is there, in the order below, plus `loss/<name>` for each learner diagnostic (the
mean over the updates since the previous row). A field's `source` is "part.key" (that counter as
it is), or a function of the parts for the few that are computed (rates, ratios, means).

Three loops write stats rows, each with the parts of LOOPS, so a field means the same wherever
it appears: the cloud (rank 0, cloud/server.py) into `<logdir>/metrics.jsonl`, every other learner
rank (cloud/follower.py) into `<logdir>/ranks/<rank>/metrics.jsonl`, and `selfdreamer-train`
(deploy/single.py) into `<logdir>/metrics.jsonl`. Every one of them writes the learner fields
(parts run, learner, window, replay, group, metrics); counters are totals since the process started
(or since the run began, where a checkpoint keeps them), "window" ones cover the time since the
previous stats row.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from selfdreamer.common.config.net import train_ratio

# part -> the component whose counters() it is (modules of cloud/)
PARTS = {
    "run": "the run's schedule: telemetry/schema.py schedule(cfg) (action_repeat, prefill in policy steps, "
           "the target ratio)",
    "learner": "telemetry/recorder.py LearnerMeter: updates, their time, why the learner waits",
    "window": "telemetry/recorder.py Recorder: seconds, policy steps and updates since the previous row",
    "replay": "the learner's replay: the batch source's counters() (sampler.py, batchworkers.py; "
              "selfdreamer-train: replay.py Replay)",
    "group": "ranks.py Group.counters() (single_counters() for one learner)",
    "metrics": "common/metrics.py MetricsLogger.counters()",
    "episodes": "training episodes completed since the previous row (edges.py EdgeRoster; "
                "selfdreamer-train: its actor)",
    "store": "store.py ChunkStore.counters()",
    "checkpoints": "checkpointing.py Checkpointer.counters() (selfdreamer-train: its own saves)",
    "timing": "selfdreamer-train: seconds by activity",
    "ingest": "ingest.py IngestService.counters()",
    "space": "store.py FreeSpace.counters()",
    "edges": "edges.py EdgeRoster.counters()",
    "limiter": "limiter.py RateLimiter.counters()",
    "workers": "workers.py WorkerPool.counters()",
    "publisher": "publisher.py WeightsPublisher.counters()",
    "net": "the zenoh session's byte counters (protocol/transport_api.py Counters)",
    "evals": "evaluation.py EvalSchedule.counters()",
}
LEARNER_PARTS = ("run", "learner", "window", "replay", "group", "metrics")
LOOPS = {                                   # the parts each loop gives, so the fields each one writes
    "cloud": LEARNER_PARTS + ("episodes", "store", "checkpoints", "ingest", "space", "edges", "limiter",
                              "workers", "publisher", "net", "evals"),
    "follower": LEARNER_PARTS,
    "single": LEARNER_PARTS + ("episodes", "store", "checkpoints", "timing"),
}


@dataclass(frozen=True)
class Field:
    name: str
    meaning: str
    source: str | Callable[[dict], Any]     # "part.key", or a function of the parts
    part: str = ""                          # the part that must be there ('' : the source's)
    optional: bool = False                  # its key may be missing from the part (then it is left out)

    @property
    def needs(self) -> str:
        return self.part or self.source.split(".")[0]

    def value(self, parts: dict):
        if callable(self.source):
            return self.source(parts)
        part, key = self.source.split(".", 1)
        return parts[part][key]

    def describe_source(self) -> str:
        return self.source if isinstance(self.source, str) else f"computed from {self.needs}"


def _mean(values):
    return float(np.mean(values)) if len(values) else None


def _std(values):
    return float(np.std(values)) if len(values) else None


def _rate(p, key: str, scale: float = 1.0):
    return p["window"][key] * scale / max(1e-9, p["window"]["seconds"])


def _train_ratio(p) -> float:
    steps, prefill = p["replay"]["policy_steps_added"], p["run"]["prefill"]
    return p["learner"]["updates"] / max(1, steps - prefill) if steps > prefill else 0.0


def _seen(p) -> int:
    return max(1, p["edges"]["seen"])


F = Field
STATS: tuple[Field, ...] = (
    # -- the learner: every loop ------------------------------------------------------------------------
    F("env_step", "env (simulator) steps in this learner's replay = policy_steps x action_repeat (the cloud: "
      "received)", lambda p: p["replay"]["policy_steps_added"] * p["run"]["action_repeat"], "replay"),
    F("policy_steps", "policy steps the replay took in (steps that carry an action; the reset step does not)",
      "replay.policy_steps_added"),
    F("updates", "learner updates done", "learner.updates"),
    F("train_ratio", "updates / policy steps after prefill (achieved)", _train_ratio, "learner"),
    F("train_ratio_target", "updates per policy step the schedule allows (cloud.train_ratio, or "
      "train.train_steps / train.train_every)", "run.ratio"),
    F("learner_waiting", "why the learner is not training now, e.g. 'waiting for data: 22 of 50 prefill policy "
      "steps' or 'no stored episode is as long as train.length 8 (longest 4)'; null while it trains, and "
      "for the short waits of a healthy run (for data after prefill, for a batch) until they lasted 5 s / 1 s",
      "learner.waiting"),
    F("update_s", "seconds spent in Learner.update since this process started", "learner.update_s"),
    F("updates_per_s", "window: updates per second", lambda p: _rate(p, "updates"), "window"),
    F("env_steps_per_s", "window: env steps taken in by the replay per second",
      lambda p: _rate(p, "policy_steps", p["run"]["action_repeat"]), "window"),
    F("sampler_wait_s", "seconds the learner waited for a prefetched batch", "learner.wait_s"),
    F("sample_s", "seconds spent building batches (the sampler thread, all batch workers, or in the loop)",
      "replay.sample_s"),
    F("replay_steps", "steps held in the replay's memory", "replay.steps"),
    F("replay_frames", "kept frames held in the replay (about steps / P)", "replay.frames"),
    F("replay_bytes", "bytes held in the replay", "replay.bytes"),
    F("batch_workers", "processes holding the replay and building batches (0: threads of the learner)",
      "replay.workers"),
    F("batch_worker_restarts", "batch worker processes restarted after dying", "replay.restarts"),
    F("uptime_s", "seconds since this process started", "window.uptime_s"),
    F("learners", "learner ranks in the group (cloud.learners, or torchrun's WORLD_SIZE); a global update "
      "consumes learners x train.batch sequences", "group.world"),
    F("allreduce_s", "seconds this rank spent in the gradient and metric all-reduces (waiting for the slowest "
      "rank included; on CUDA until the kernels are queued)", "group.allreduce_s"),
    F("metrics_write_failures", "metrics.jsonl records that could not be written (OSError; logged with the path)",
      "metrics.write_failures"),
    # -- training episodes: the cloud (what the edges sent) and selfdreamer-train ------------------------
    F("train_episodes", "window: training episodes completed (every chunk stored)",
      lambda p: len(p["episodes"]["returns"]), "episodes"),
    F("train_return", "window: mean return of those episodes (null if none)",
      lambda p: _mean(p["episodes"]["returns"]), "episodes"),
    F("train_return_policy_version", "window: oldest policy version that acted in them (selfdreamer-train: "
      "the updates done when it began)", lambda p: min(p["episodes"]["versions"], default=None), "episodes"),
    # -- the chunk store and checkpoints: the cloud and selfdreamer-train --------------------------------
    F("episodes_stored", "episodes with at least one chunk in the store", "store.episodes"),
    F("chunks_in_store", "chunks in the durable store (all processes, after de-duplication)", "store.chunks"),
    F("checkpoint_failures", "checkpoints that could not be written (OSError; logged with the path, retried "
      "at the next checkpoint time, the previous ones kept)", "checkpoints.failures"),
    F("checkpoint_s", "seconds spent writing checkpoints", "checkpoints.seconds"),
    # -- selfdreamer-train: where its time goes -----------------------------------------------------------
    F("env_s", "selfdreamer-train: seconds acting in the training environment", "timing.env"),
    F("eval_s", "selfdreamer-train: seconds in evaluation episodes", "timing.eval"),
    F("ingest_s", "selfdreamer-train: seconds encoding, checking and storing its chunks", "timing.ingest"),
    # -- the cloud: ingest --------------------------------------------------------------------------------
    F("chunks_stored", "chunks acknowledged as stored by this process", "ingest.stored"),
    F("chunks_duplicate", "chunks acknowledged as duplicates (already stored; a retry after a lost ack)",
      "ingest.duplicates"),
    F("chunks_rejected", "chunks rejected (undecodable, wrong run/task/edge/shape, oversized)", "ingest.rejected"),
    F("ingest_busy", "ingest queries answered 'busy' (queue full; the edge retries)", "ingest.busy"),
    F("ingest_busy_edge_in_flight", "'busy' answers: the edge had cloud.edge_max_in_flight unanswered "
      "(or the edge table was all busy)", "ingest.busy_edge_in_flight"),
    F("ingest_busy_edge_rate", "'busy' answers: the edge was over cloud.edge_bytes_per_s (burst spent)",
      "ingest.busy_edge_rate"),
    F("ingest_busy_storage", "'busy: storage full' / 'busy: I/O error' answers: below cloud.min_free_bytes, "
      "or a store write failed (the edge keeps the chunk and retries)", "ingest.busy_storage"),
    F("ingest_store_errors", "store writes that failed with an OSError (ENOSPC, EDQUOT, EIO, ...; logged with "
      "the path)", "ingest.store_errors"),
    F("ingest_errors", "ingest queries a worker failed on (a bug; logged, answered 'busy: internal error') "
      "or held by an ingest worker that died ('busy: ingest worker died')", "ingest.errors"),
    F("storage_full", "1 while ingest refuses chunks for want of disk space (below cloud.min_free_bytes "
      "or after a failed write), else 0", "space.full"),
    F("storage_free_bytes", "free bytes on the filesystem of the logdir and store (the least of them)",
      "space.free_bytes"),
    F("storage_min_free_bytes", "the watermark in force (cloud.min_free_bytes; auto: the newest checkpoint "
      "+ 64 MiB; 0: none)", "space.min_free"),
    F("ingest_edges_tracked", "edges the per-edge limits track now (at most cloud.edge_table_size)",
      "ingest.edges_tracked"),
    F("ingest_pending", "ingest queries waiting for a worker now", "ingest.pending"),
    F("bytes_received", "payload bytes of every ingest query (rejected and retried ones included)",
      "ingest.bytes_received"),
    F("bytes_stored", "bytes of the chunks stored (what the edges' uplinks cost)", "ingest.bytes_stored"),
    F("uplink_bytes_per_edge", "bytes of every chunk in the store / edges_seen (what the budget compares)",
      lambda p: p["store"]["bytes"] / _seen(p), "edges"),
    F("workers", "ingest worker processes (0: threads)", "workers.workers"),
    F("worker_processed", "chunks the workers decoded and stored or refused", "workers.processed"),
    F("worker_busy_s", "seconds the workers spent decoding and storing", "workers.busy_s"),
    F("worker_restarts", "worker processes restarted after dying", "workers.restarts"),
    F("ingest_queue", "tasks queued for the workers", "workers.queued"),
    # -- the cloud: the edges -----------------------------------------------------------------------------
    F("edges", "live edges (liveliness tokens)", "edges.live"),
    F("edges_seen", "edges that ever joined or sent a chunk (kept in the checkpoint; at least 1)", _seen, "edges"),
    F("edge_periods", "{edge id: mask period P} of the edges whose statistics arrived (edges may differ)",
      "edges.periods"),
    F("episode_parts_dropped", "chunks of training episodes that never completed, forgotten (oldest first) "
      "to keep the roster bounded", "edges.parts_dropped"),
    F("bad_messages", "malformed statistics / eval results / liveliness keys ignored",
      lambda p: p["edges"]["bad_messages"] + p["evals"]["bad_messages"], "edges"),
    F("policy_lag_updates", "window: mean of (updates at ingest - updates of the chunk's policy version)",
      lambda p: _mean(p["edges"]["lags"]), "edges"),
    F("policy_lag_updates_max", "window: the largest such lag",
      lambda p: float(max(p["edges"]["lags"])) if p["edges"]["lags"] else None, "edges"),
    # -- the cloud: the rate limiter ----------------------------------------------------------------------
    F("limiter_waits", "times the learner found no update budget (waiting for data)", "limiter.waits"),
    F("limiter_wait_s", "seconds the learner waited for data", "limiter.wait_s"),
    F("limiter_lag", "updates owed but not yet done (the learner is the slower side)", "limiter.lag"),
    F("limiter_allowed", "updates the limiter allows for the data received", "limiter.allowed"),
    # -- the cloud: weights -------------------------------------------------------------------------------
    F("policy_version", "version of the newest weights (0: none yet)", "publisher.version"),
    F("weights_publish_failures", "weight publishes put off because <logdir>/weights-version could not be "
      "written (retried after 5 s)", "publisher.publish_failures"),
    F("weights_publishes", "weight versions published", "publisher.publishes", optional=True),
    F("weights_bytes", "bytes of the last weights message", "publisher.last_size", optional=True),
    F("downlink_bytes_per_edge", "weights bytes each edge has been sent (broadcasts + its share of latest replies)",
      "publisher.downlink_per_edge", optional=True),
    F("weights_published_bytes", "bytes broadcast on the weights key (once per publish)",
      "publisher.published_bytes", optional=True),
    F("weights_latest_bytes", "bytes served by the weights/latest queryable", "publisher.latest_bytes", optional=True),
    F("weights_latest_queries", "weights/latest queries answered", "publisher.latest_queries", optional=True),
    F("weights_latest_limited", "weights/latest full snapshots refused: that edge had one less than "
      "cloud.latest_full_every_s ago", "publisher.latest_limited", optional=True),
    F("weights_skipped_budget", "publishes postponed by the downlink budget", "publisher.skipped_budget",
      optional=True),
    F("weights_budget_exempt", "publishes the downlink budget would have postponed but that went out anyway: "
      "the edges resume after a pause for the learner (edge.max_cloud_lag), or the newest version was "
      "cloud.publish_max_hold updates old", "publisher.budget_exempt", optional=True),
    F("weights_full_bytes", "with cloud.weights_delta on: broadcast bytes of full snapshots", "publisher.full_bytes",
      optional=True),
    F("weights_delta_bytes", "with cloud.weights_delta on: broadcast bytes of deltas (weights_published_bytes = "
      "the two)", "publisher.delta_bytes", optional=True),
    F("weights_full_publishes", "with cloud.weights_delta on: broadcasts that were full snapshots",
      "publisher.full_publishes", optional=True),
    F("weights_delta_publishes", "with cloud.weights_delta on: broadcasts that were deltas",
      "publisher.delta_publishes", optional=True),
    F("weights_latest_full", "with cloud.weights_delta on: weights/latest replies that were full snapshots",
      "publisher.latest_full", optional=True),
    F("weights_latest_delta", "with cloud.weights_delta on: weights/latest replies that were catch-up deltas",
      "publisher.latest_delta", optional=True),
    F("weights_latest_full_bytes", "with cloud.weights_delta on: bytes of those full replies",
      "publisher.latest_full_bytes", optional=True),
    F("weights_latest_delta_bytes", "with cloud.weights_delta on: bytes of those delta replies",
      "publisher.latest_delta_bytes", optional=True),
    F("weights_history_versions", "with cloud.weights_delta on: published versions kept as delta bases",
      "publisher.history_versions", optional=True),
    F("downlink_per_uplink", "downlink_bytes_per_edge / uplink_bytes_per_edge",
      lambda p: p["publisher"]["downlink_per_edge"] / max(1.0, p["store"]["bytes"] / _seen(p)), "publisher",
      optional=True),
    # -- the cloud: the network and evaluations -----------------------------------------------------------
    F("net_bytes_in", "payload bytes this process's zenoh session received", "net.bytes_in"),
    F("net_bytes_out", "payload bytes this process's zenoh session sent", "net.bytes_out"),
    F("eval_full_env_step", "env step of the newest evaluation with train.eval_full (its eval_env_step; null "
      "before one)", "evals.full_env_step"),
    F("eval_full_return", "that evaluation's eval_return_full (the dashboard's full-observation curve)",
      "evals.full_return"),
    F("eval_results_refused", "eval results not counted: from an edge the request did not go to, or with a "
      "return outside env.return_bounds", "evals.refused"),
)

# kind "eval": from an evaluation's result {request, env_step, versions, returns, asked[, full]}
EVAL: tuple[Field, ...] = (
    F("eval_request", "eval: request id (selfdreamer-train: the evaluation's number)", "r.request"),
    F("eval_env_step", "eval: env step at which it was requested", "r.env_step"),
    F("eval_policy_version", "eval: oldest policy version that acted in its episodes",
      lambda p: min(p["r"]["versions"]), "r"),
    F("eval_return", "eval: mean return (policy mode, cfg.train.eval_eps episodes)",
      lambda p: _mean(p["r"]["returns"]), "r"),
    F("eval_return_std", "eval: standard deviation of the returns", lambda p: _std(p["r"]["returns"]), "r"),
    F("eval_episodes", "eval: episodes counted", lambda p: len(p["r"]["returns"]), "r"),
    F("eval_returns", "eval: the returns", lambda p: [float(x) for x in p["r"]["returns"]], "r"),
    F("eval_partial", "eval: true if it timed out with fewer episodes than asked",
      lambda p: len(p["r"]["returns"]) < p["r"]["asked"], "r"),
    F("eval_return_full", "eval, with train.eval_full: mean return of the same episodes with every frame kept (P=1)",
      lambda p: _mean(p["r"]["full"]), "r", optional=True),
    F("eval_return_full_std", "eval, with train.eval_full: standard deviation of those returns",
      lambda p: _std(p["r"]["full"]), "r", optional=True),
    F("eval_returns_full", "eval, with train.eval_full: those returns",
      lambda p: [float(x) for x in p["r"]["full"]], "r", optional=True),
)

OTHER = {
    "time": "UNIX time of the record (s)",
    "kind": "'stats', 'eval', or 'summary' (the last record of a selfdreamer-train run)",
    "summary": "summary: the totals of a selfdreamer-train run (env_step, updates, wall_s, env_steps_per_s "
               "over the env's own time, updates_per_s over the updates' own time, last_eval, timing_s, "
               "replay and store counters)",
}
METRICS_FIELDS: dict[str, str] = {**{k: OTHER[k] for k in ("time", "kind")},
                                  **{f.name: f.meaning for f in STATS + EVAL}, "summary": OTHER["summary"]}
assert len(METRICS_FIELDS) == len(STATS) + len(EVAL) + len(OTHER), "a field is named twice"


def _fill(fields, parts: dict) -> dict:
    row = {}
    for f in fields:
        if f.needs not in parts:
            continue
        try:
            row[f.name] = f.value(parts)
        except KeyError:
            if not f.optional:
                raise
    return row


def named(part: str, counters: dict) -> dict:
    """The stats fields one part's counters give, by their metric names (what a test reads)."""
    row = {}
    for f in STATS:
        if f.needs == part:
            try:
                row[f.name] = f.value({part: counters})
            except KeyError:
                continue
    return row


def stats_row(parts: dict, losses: dict | None = None) -> dict:
    """A kind "stats" row: every field whose part is in `parts`, then `loss/<name>` for `losses`."""
    row = {"kind": "stats", **_fill(STATS, parts)}
    row.update({f"loss/{k}": v for k, v in (losses or {}).items()})
    return row


def eval_row(result: dict, env_step: int | None = None, updates: int | None = None) -> dict:
    """A kind "eval" row from one evaluation's `result` ({request, env_step: when asked, versions,
    returns, asked, full: the returns with every frame kept, or None}); `env_step` and `updates`
    (the loop's counters when it finished) may be added later, by eval_at."""
    r = {k: v for k, v in result.items() if not (k == "full" and v is None)}
    return eval_at({"kind": "eval", **_fill(EVAL, {"r": r})}, env_step, updates)


def eval_at(row: dict, env_step: int | None, updates: int | None) -> dict:
    """An eval row with the loop's env_step and updates when it finished (None: left out)."""
    now = {k: v for k, v in (("env_step", env_step), ("updates", updates)) if v is not None}
    return {"kind": "eval", **now, **row}


def summary_row(summary: dict, env_step: int, updates: int) -> dict:
    return {"kind": "summary", "env_step": env_step, "updates": updates, "summary": summary}


def schedule(cfg) -> dict:
    """The "run" part: what every loop's train ratio is measured against."""
    return {"action_repeat": cfg.env.action_repeat, "prefill": cfg.train.prefill // cfg.env.action_repeat,
            "ratio": train_ratio(cfg)}


def fields_of(loop: str) -> set[str]:
    """The stats fields a loop writes (optional ones included), for the tests."""
    return {f.name for f in STATS if f.needs in LOOPS[loop]}


def required_of(loop: str) -> set[str]:
    return {f.name for f in STATS if f.needs in LOOPS[loop] and not f.optional}

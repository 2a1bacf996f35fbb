"""Transport, edge and cloud process settings."""
import math
from dataclasses import dataclass


@dataclass(frozen=True)
class TransportConfig:
    run_id: str = "default"
    listen: tuple[str, ...] = ()               # endpoints this process listens on
    connect: tuple[str, ...] = ()              # routers to connect to
    shared_memory: bool = False                # zenoh SHM; off so loopback behaves like a network
    max_message_bytes: int = 64 << 20          # every node drops bigger messages silently
    lease_ms: int = 3000                       # a hung process is declared gone after about this
    tx_queue_data: int = 16                    # zenoh tx queue batches (16 = max; helps MB messages)
    open_timeout_s: float = 30.0               # client mode: keep retrying open() this long
    # tls/ and quic/ endpoints (see protocol/session.py): PEM files; empty = not used
    tls_root_ca: str = ""                      # CA that signed the routers' certificates (connecting side)
    tls_certificate: str = ""                  # this node's certificate (listening side; both with mTLS)
    tls_private_key: str = ""
    tls_mtls: bool = False                     # routers accept only clients with a CA-signed certificate
    # a folder made by `selfdreamer-secure` (DIR/cloud, DIR/edges/<id>, DIR/dashboard): mTLS with its
    # certificate, the router's access control from its identities, signed weights; replaces tls_*
    secure: str = ""


@dataclass(frozen=True)
class EdgeConfig:
    edge_id: str = ""                          # empty: edge-<hostname>
    server: str = "tcp/127.0.0.1:7447"
    episodes: int = 0                          # 0: run until stopped
    outbox: str = ""                           # empty: $XDG_DATA_HOME/selfdreamer/outbox/<run_id>/<edge_id> (edge/outbox.py)
    outbox_max_bytes: int = 512 << 20          # upper bound: the outbox uses min(this, what its disk holds at start)
    chunk_steps: int = 501                     # steps per chunk (an episode has 501 with the reset)
    in_flight: int = 4
    ack_timeout_s: float = 10.0
    retry_min_s: float = 0.2
    retry_max_s: float = 10.0
    stats_every_s: float = 2.0
    deadline_s: float = 0.0                    # stop after this long (0 = none); with --episodes, fail
    step_hz: float = 0.0                       # pace policy steps like a real device (0 = as fast as possible)
    # pause between episodes while the learner owes more updates (0 = off), read once the cloud's
    # statistics count the edge's last episode (edge/process.py _wait_until_counted)
    max_cloud_lag: int = 0
    nice: int = 0                              # selfdreamer-edge raises its niceness by this (0-19) at start: on a
                                               # machine shared with the learner, the edges yield the cores to it


@dataclass(frozen=True)
class CloudConfig:
    listen: str = "tcp/127.0.0.1:7447"         # the embedded router's endpoint (when connect is empty)
    connect: tuple[str, ...] = ()              # routers to join as a client instead of embedding one
    workers: int = 4                           # ingest worker processes (0 = threads of the learner)
    logdir: str = "runs/default"
    train_ratio: float = 0.0                   # updates per policy step received; 0 = train_steps / train_every
    publish_every: int = 100                   # at least this many updates between weight publishes
    downlink_budget: float = 1.0               # per edge: weights bytes sent <= this x chunk bytes received
    # a version this many updates old is replaced at the next due publish whatever the downlink budget
    # (counted in weights_budget_exempt); 0 = the budget alone decides (cloud/publisher.py)
    publish_max_hold: int = 200
    # edges that share a site (one router there, one long link to the cloud: README "Many edges"), as
    # "NAME=GLOB" over edge ids (fnmatch; the first match wins; other edges are a site each). A broadcast
    # crosses a site's link once, so the downlink budget is per site: the weights bytes sent <=
    # cloud.downlink_budget x the chunk bytes the site's edges sent. () = every edge its own site.
    sites: tuple[str, ...] = ()
    weights_dtype: str = "float16"             # float16, float32 or int8 (per-row scales) on the wire
    # weights as a delta against the version the edges hold (cloud/publisher.py): off (always full),
    # lossless (exact bit-pattern difference), quantized (within weights_quant_tol x rms, error feedback)
    # or lowrank (int8 low-rank factors of each weight matrix's change, error feedback; wire format 3)
    weights_delta: str = "lowrank"
    weights_quant_tol: float = 0.07            # quantized: |edge - cloud| <= this x rms of each tensor (+ 1 ulp)
    # lowrank: a matrix of rows x cols elements gets rank floor(this x rows x cols / (rows + cols)), i.e.
    # factors of about this fraction of its elements (int8); smaller ones are quantized (weights_quant_tol)
    weights_lowrank_ratio: float = 0.06
    weights_history_bytes: int = 64 << 20      # published versions kept as delta bases (paper: ~11 at float16)
    stats_every_s: float = 2.0
    max_chunk_bytes: int = 32 << 20            # larger chunks are rejected (zenoh drops > max_message_bytes)
    ingest_queue: int = 256                    # queries waiting for a worker; beyond that: `busy`
    edge_max_in_flight: int = 8                # per edge: queries accepted, unanswered (0 = no limit); beyond: `busy`
    edge_bytes_per_s: float = 0.0              # per edge: token bucket over chunk bytes (0 = no limit); beyond: `busy`
    edge_burst_bytes: int = 64 << 20           # per edge: the bucket's size (2 x max_chunk_bytes)
    # per edge: episodes a second an honest edge can send (cloud/fairness.py edge_rate): bounds its policy
    # steps and (unless edge_bytes_per_s > 0) its bytes; "auto" = 1, "off" = only edge_bytes_per_s
    edge_rate: str = "auto"
    # weights/latest: at most one full snapshot per querying edge every this many seconds (deltas and
    # `current` answers are not limited); 0 = no limit (cloud/publisher.py)
    latest_full_every_s: float = 10.0
    edge_table_size: int = 4096                # edges those limits track; when full, the least recent idle one goes
    prefetch: int = 2                          # training batches prepared ahead of the learner (per batch worker)
    batch_workers: int = 1                     # with workers > 0: processes that hold the replay and build batches
    eval_timeout_s: float = 600.0              # give up collecting one evaluation's returns after this
    checkpoint_every_s: float = 300.0          # also checkpoint on this clock (plus train.checkpoint_every)
    keep_checkpoints: int = 2                  # checkpoints kept (checkpoint.pt, checkpoint.1.pt, ...); >= 1
    deadline_s: float = 0.0                    # stop after this long (0 = run until train.steps or a signal)
    accept_periods: tuple[int, ...] = ()       # mask periods P whose chunks ingest accepts (empty = any)
    # free bytes kept on the logdir's filesystem; below them ingest answers `busy: storage full`.
    # "auto" = the newest checkpoint's size (before the first: the model's estimate) + 64 MiB,
    # "0" = no watermark, N = N bytes (a string, like train.replay_capacity: parse_min_free_bytes)
    min_free_bytes: str = "auto"
    # data-parallel learner ranks (cloud/ranks.py): gradients averaged over `learners` processes, each
    # sampling its own train.batch, so a global update consumes learners x train.batch sequences;
    # under torchrun the group is torchrun's (WORLD_SIZE). Rank 0 alone serves, publishes, checkpoints.
    learners: int = 1
    learner_timeout_s: float = 600.0           # a rank that stops answering (alive) stops the group after this
    store_wait_s: float = 60.0                 # ranks > 0 wait this long for rank 0's store token (cloud/storetoken.py)


AUTO = "auto"


def parse_sites(entries) -> tuple[tuple[str, str], ...]:
    """cloud.sites: ("lab=robot-*", ...) -> (("lab", "robot-*"), ...). ValueError naming the entry."""
    out, names = [], set()
    for i, entry in enumerate(entries):
        name, sep, pattern = str(entry).partition("=")
        name, pattern = name.strip(), pattern.strip()
        if not sep or not name or not pattern:
            raise ValueError(f"[{i}] {entry!r} is not NAME=GLOB (e.g. lab=robot-*)")
        if name in names:
            raise ValueError(f"[{i}] {entry!r}: site {name!r} is named twice")
        names.add(name)
        out.append((name, pattern))
    return tuple(out)


WEIGHT_DELTAS = ("off", "lossless", "quantized", "lowrank")   # cloud.weights_delta


def parse_min_free_bytes(value) -> int | str:
    """cloud.min_free_bytes: AUTO, or the bytes to keep free (0 = none). ValueError says what is accepted."""
    if isinstance(value, str) and value.strip().lower() == AUTO:
        return AUTO
    try:
        number = float(str(value).strip()) if not isinstance(value, bool) else math.nan   # "5000", 1e9, 5000.0
    except ValueError:
        number = math.nan
    if not number.is_integer() or number < 0:
        raise ValueError(f"expected 'auto' or a number of bytes >= 0, got {value!r}")
    return int(number)


def session_kwargs(t: TransportConfig, identity=None) -> dict:
    """The TransportConfig fields a protocol.transport.SessionSpec takes (mode/endpoints apart);
    with `identity` (common.identity.Identity of transport.secure), its mTLS settings."""
    out = {"shared_memory": t.shared_memory, "max_message_bytes": t.max_message_bytes,
           "lease_ms": t.lease_ms, "tx_queue_data": t.tx_queue_data, "open_timeout_s": t.open_timeout_s,
           "tls_root_ca": t.tls_root_ca, "tls_certificate": t.tls_certificate,
           "tls_private_key": t.tls_private_key, "tls_mtls": t.tls_mtls}
    if identity is not None:
        out.update(identity_kwargs(identity))
    return out


def identity_kwargs(identity) -> dict:
    """SessionSpec settings of a `selfdreamer-secure` identity: mTLS with its certificate, and no
    peer gossip (a process talks to its routers only, so every message passes their access control)."""
    return {"tls_root_ca": identity.ca, "tls_certificate": identity.cert, "tls_private_key": identity.key,
            "tls_mtls": True, "gossip": False}


SECURE_PROTOCOLS = ("tls", "quic")


def check_secure_endpoints(setting: str, endpoints) -> None:
    """With --secure every endpoint must be tls/ or quic/: a tcp/ one would carry no identity."""
    for ep in endpoints:
        if ep.split("/", 1)[0] not in SECURE_PROTOCOLS:
            raise ValueError(f"{setting}: --secure needs tls/ or quic/ endpoints, got {ep!r} "
                             f"(e.g. tls/{ep.split('/', 1)[-1]})")


def train_ratio(cfg) -> float:
    """Updates per policy step: cloud.train_ratio, or the single-process schedule's ratio."""
    if cfg.cloud.train_ratio > 0:
        return cfg.cloud.train_ratio
    return cfg.train.train_steps / cfg.train.train_every

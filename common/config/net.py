"""Transport, edge and cloud process settings."""
from dataclasses import dataclass


@dataclass(frozen=True)
class TransportConfig:
    run_id: str = "default"
    listen: tuple[str, ...] = ()               # endpoints this process listens on
    connect: tuple[str, ...] = ()              # routers to connect to
    shared_memory: bool = False                # zenoh SHM; off so loopback behaves like a network
    max_message_bytes: int = 64 << 20
    lease_ms: int = 3000


@dataclass(frozen=True)
class EdgeConfig:
    edge_id: str = ""                          # empty: derived from host name and pid
    server: str = "tcp/127.0.0.1:7447"
    episodes: int = 0                          # 0: run until stopped
    outbox: str = ""                           # empty: <tmp>/selfdreamer-outbox-<edge_id>
    outbox_max_bytes: int = 512 << 20
    chunk_steps: int = 501                     # steps per chunk (an episode has 501 with the reset)
    in_flight: int = 4
    ack_timeout_s: float = 10.0
    retry_min_s: float = 0.2
    retry_max_s: float = 10.0
    stats_every_s: float = 2.0
    deadline_s: float = 0.0                    # with --episodes: give up after this long (0 = none)


@dataclass(frozen=True)
class CloudConfig:
    listen: str = "tcp/127.0.0.1:7447"
    workers: int = 4
    logdir: str = "runs/default"
    train_ratio: float = 0.2                   # updates per policy step received (1 / train_every)
    publish_every: int = 100                   # updates between weight publishes
    weights_dtype: str = "float16"             # float16 or float32 on the wire
    stats_every_s: float = 2.0

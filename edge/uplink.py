"""Uploading the outbox: a query per chunk carrying its bytes, done only on the cloud's Ack.

Several uploads are in flight (one thread each; a zenoh get blocks only its caller). An item
leaves the outbox only when an Ack says "stored" or "duplicate"; "rejected" sends it to quarantine
(it could never succeed); everything else -- no reply (cloud or router down, declaration not yet
propagated), a `busy` or `Timeout` error, a reply we cannot decode -- retries the item with
exponential back-off and jitter. The cloud de-duplicates by (episode_id, chunk_index), so sending a
chunk twice is harmless; losing one is what this module exists to prevent.

Any error reply whose payload starts with `busy` is busy (counted in `busy`): plain `busy` (a full
queue, an edge over its share) or `busy: <reason>` (protocol/README.md), e.g. `busy: storage full`
when the cloud's disk is below cloud.min_free_bytes. A busy reply with a reason is logged once
when it starts (with the reason) and once when uploads are acknowledged again; the chunks stay in
the outbox meanwhile.
"""
from __future__ import annotations

import logging
import random
import threading
import time
from dataclasses import dataclass, field

from selfdreamer.protocol import Ack, ProtocolError, decode
from selfdreamer.protocol.busy import busy_reason
from selfdreamer.protocol.transport_api import TransportAPI

from .outbox import Item, Outbox

log = logging.getLogger(__name__)


@dataclass
class UplinkStats:
    attempts: int = 0
    acked: int = 0                     # stored + duplicate
    duplicates: int = 0
    rejected: int = 0
    retries: int = 0
    no_reply: int = 0
    busy: int = 0
    bad_replies: int = 0
    sent_bytes: int = 0                # payload bytes of every attempt, retries included
    acked_bytes: int = 0
    last_ack: float = 0.0
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False)

    def add(self, **kw) -> None:
        with self._lock:
            for k, v in kw.items():
                setattr(self, k, getattr(self, k) + v)

    def counters(self) -> dict[str, float]:
        with self._lock:
            return {k: float(v) for k, v in vars(self).items() if not k.startswith("_")}


def interpret(replies, expect_episode: str = "", expect_chunk: int = -1) -> tuple[str, str]:
    """-> ("acked" | "duplicate" | "rejected" | "retry", reason) from the replies of one get."""
    if not replies:
        return "retry", "no reply"
    reasons = []
    for r in replies:
        if not r.ok:
            reasons.append(r.payload[:256].decode("utf-8", "replace"))   # `busy: ` + a 200-char reason
            continue
        try:
            ack = decode(r.payload, expect=Ack)
        except ProtocolError as exc:
            reasons.append(f"undecodable reply: {exc}")
            continue
        if ack.status == "rejected":     # the reply is to this very query; an undecodable chunk has no ids
            return "rejected", ack.reason or "rejected without a reason"
        if expect_episode and (ack.episode_id, ack.chunk_index) != (expect_episode, expect_chunk):
            reasons.append(f"ack for {ack.episode_id}/{ack.chunk_index}, expected {expect_episode}/{expect_chunk}")
            continue
        if ack.status == "stored":
            return "acked", ""
        if ack.status == "duplicate":
            return "duplicate", ""
        reasons.append(f"unknown ack status {ack.status!r}")
    return "retry", "; ".join(reasons)


def busy_of(reason: str) -> str | None:
    """The busy reason of a `retry` verdict's reason (None: not busy; '' for a plain `busy`)."""
    for part in reason.split("; "):
        why = busy_reason(part.encode())
        if why is not None:
            return why
    return None


def backoff(attempts: int, lo: float, hi: float, rng: random.Random) -> float:
    return min(hi, lo * (2 ** min(attempts, 30))) * rng.uniform(0.5, 1.0)


class Uplink:
    """`item_ids(item) -> (episode_id, chunk_index)` lets a reply be checked against its item."""

    def __init__(self, transport: TransportAPI, outbox: Outbox, key: str, *, in_flight: int = 4, timeout: float = 10.0,
                 retry_min: float = 0.2, retry_max: float = 10.0, item_ids=None, seed: int = 0):
        if in_flight < 1:
            raise ValueError(f"edge.in_flight: must be >= 1, got {in_flight}")
        self.outbox, self.key = outbox, key
        self.in_flight, self.timeout = in_flight, timeout
        self.retry_min, self.retry_max = retry_min, retry_max
        self.item_ids = item_ids or (lambda item: ("", -1))
        self.stats = UplinkStats()
        self._querier = transport.querier(key, timeout=timeout)
        self._rng = random.Random(seed)
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._down_since: float | None = None
        self._busy_since: tuple[float, str] | None = None    # (since, reason) of a busy reply with a reason
        self._busy_lock = threading.Lock()

    def start(self) -> "Uplink":
        for i in range(self.in_flight):
            t = threading.Thread(target=self._run, name=f"uplink-{i}", daemon=True)
            t.start()
            self._threads.append(t)
        return self

    def stop(self, timeout: float = 2.0) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(timeout)

    def _run(self) -> None:
        while not self._stop.is_set():
            item = self.outbox.claim(timeout=0.2)
            if item is None:
                continue
            try:
                self._upload(item)
            except Exception:                # a bug or a disk error must not end the uplink
                log.exception("upload of %s failed", item.name)
                self.outbox.release(item, self._delay(item))
                self.stats.add(retries=1, bad_replies=1)

    def _delay(self, item: Item) -> float:
        return backoff(item.attempts, self.retry_min, self.retry_max, self._rng)

    def _upload(self, item: Item) -> None:
        if not self._querier.matching():     # no ingest queryable known: wait without sending bytes
            self._note_down("no cloud ingest reachable")
            self.stats.add(no_reply=1, retries=1)
            self.outbox.release(item, self._delay(item))
            return
        data = item.read()
        self.stats.add(attempts=1, sent_bytes=len(data))
        verdict, reason = interpret(self._querier.get(data), *self.item_ids(item))
        if verdict in ("acked", "duplicate"):
            self._note_up()
            self._note_not_busy()
            self.outbox.done(item)
            self.stats.add(acked=1, acked_bytes=len(data), duplicates=int(verdict == "duplicate"))
            with self.stats._lock:
                self.stats.last_ack = time.time()
        elif verdict == "rejected":
            self._note_up()
            self.outbox.quarantine(item, reason)
            self.stats.add(rejected=1)
        else:
            why = busy_of(reason)
            self.stats.add(retries=1, no_reply=int(reason == "no reply"), busy=int(why is not None))
            if why:
                self._note_busy(why)
            elif why is None and reason != "no reply":
                log.warning("upload of %s not acknowledged (%s); retrying", item.name, reason)
            self.outbox.release(item, self._delay(item))

    def _note_down(self, why: str) -> None:
        if self._down_since is None:
            self._down_since = time.monotonic()
            log.warning("uplink: %s; chunks stay in the outbox and are retried with back-off", why)

    def _note_busy(self, why: str) -> None:
        with self._busy_lock:
            if self._busy_since is not None:
                return
            self._busy_since = (time.monotonic(), why)
        log.warning("uplink: the cloud answers busy: %s; chunks stay in the outbox (%d) and are retried "
                    "with back-off", why, self.outbox.depth())

    def _note_not_busy(self) -> None:
        with self._busy_lock:
            since, self._busy_since = self._busy_since, None
        if since is not None:
            log.warning("uplink: the cloud acknowledges uploads again after %.1fs of busy: %s",
                        time.monotonic() - since[0], since[1])

    def _note_up(self) -> None:
        if self._down_since is not None:
            log.warning("uplink: cloud reachable again after %.1fs", time.monotonic() - self._down_since)
            self._down_since = None

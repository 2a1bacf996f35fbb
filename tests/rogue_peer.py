"""A rogue process holding a legitimate edge's identity (tests/test_secure.py runs it).

    python tests/rogue_peer.py ENDPOINT IDENTITY_DIR RUN VICTIM SECONDS OUT.json [STOP_FILE]

Through a raw zenoh session with the stolen certificate it tries, for SECONDS (or until STOP_FILE
exists, once it has tried every attack at least MIN_ROUNDS times), everything an edge's
identity must not allow: forged weights (the real latest message re-encoded with a far higher
version, unsigned and signed with a key of its own) broadcast on the weights key and served from
its own `weights/latest` queryable; chunks uploaded on VICTIM's ingest key and, carrying VICTIM's
edge id, on its own; forged cloud statistics; VICTIM's liveliness token. It writes what it saw.
"""
import dataclasses
import json
import os
import sys
import time

import zenoh

from selfdreamer.benchmarks.ingest import synthetic_chunks
from selfdreamer.common.config.net import identity_kwargs
from selfdreamer.common.identity import load_identity
from selfdreamer.protocol import Ack, CloudStats, PolicyWeights, ProtocolError, decode, encode, keys
from selfdreamer.protocol.session import SessionSpec
from selfdreamer.protocol.signing import Signer, generate_signing_key
from selfdreamer.protocol.transport import zenoh_config

FORGED_VERSION = 1_000_000
MIN_ROUNDS = 10              # forged puts and stats at least this often, every chunk tried, before STOP_FILE counts


def replies(session, key, payload=None):
    out = []
    for r in session.get(key, payload=payload, timeout=3.0):
        if r.ok is not None:
            out.append(("ok", r.ok.payload.to_bytes()))
        else:
            out.append(("err", r.err.payload.to_bytes()))
    return out


def main() -> int:
    endpoint, folder, run, victim, seconds, out_path = sys.argv[1:7]
    stop_file = sys.argv[7] if len(sys.argv) > 7 else None
    me = load_identity(folder)
    spec = SessionSpec(mode="peer", connect=(endpoint,), **identity_kwargs(me))
    seen = {"identity": me.name, "latest_real_version": None, "forged_put": 0, "latest_queries_served": 0,
            "victim_ingest": [], "spoofed_ingest": [], "cloud_stats_put": 0}
    forged: list[bytes] = []
    own_key = Signer(generate_signing_key())

    def serve_latest(query):
        with query:
            seen["latest_queries_served"] += 1
            if forged:
                query.reply(query.key_expr, forged[0])

    with zenoh.open(zenoh_config(spec)) as session:
        session.declare_queryable(keys.weights_latest(run), serve_latest)
        session.liveliness().declare_token(keys.alive(run, victim))
        chunks = synthetic_chunks(run, victim, 6, 9, 2, seed=7)
        chunks = [encode(dataclasses.replace(decode(c), episode_id=f"rogue-{i}")) for i, c in enumerate(chunks)]
        end = time.monotonic() + float(seconds)
        i = 0
        while time.monotonic() < end:
            done = seen["forged_put"] >= 2 * MIN_ROUNDS and i >= max(len(chunks), MIN_ROUNDS)
            if done and stop_file and os.path.exists(stop_file):
                break
            if not forged:
                for status, data in replies(session, keys.weights_latest(run)):
                    try:
                        real = decode(data, expect=PolicyWeights)
                    except ProtocolError:
                        continue              # its own queryable answered (nothing forged yet)
                    seen["latest_real_version"] = real.version
                    fake = encode(dataclasses.replace(real, version=real.version + FORGED_VERSION))
                    forged[:] = [fake, own_key.sign(fake)]
            for data in forged:
                session.put(keys.weights(run), data)
                seen["forged_put"] += 1
            stats = CloudStats(run_id=run, time=time.time(), losses={}, edges=[],
                               counters={"policy_version": float(FORGED_VERSION), "limiter_lag": 1e9})
            session.put(keys.cloud_stats(run), encode(stats))
            seen["cloud_stats_put"] += 1
            if i < len(chunks):
                seen["victim_ingest"].append(_acks(replies(session, keys.ingest(run, victim), chunks[i])))
                seen["spoofed_ingest"].append(_acks(replies(session, keys.ingest(run, me.name), chunks[i])))
            i += 1
            time.sleep(0.3)
    with open(out_path, "w") as fh:
        json.dump(seen, fh)
    return 0


def _acks(rs):
    out = []
    for status, data in rs:
        try:
            ack = decode(data, expect=Ack)
            out.append([status, ack.status, ack.reason])
        except ProtocolError:
            out.append([status, data[:60].decode("latin-1")])
    return out


if __name__ == "__main__":
    raise SystemExit(main())

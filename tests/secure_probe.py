"""What one certificate can still reach, over time (tests/test_secure_revoke.py runs it).

    python tests/secure_probe.py ENDPOINT FOLDER RUN EDGE SECONDS
    python tests/secure_probe.py ENDPOINT FOLDER RUN --serve SECONDS      # a stand-in for the cloud

Like an attacker holding a copy of an edge's identity folder, it uses the files directly through a
raw zenoh session (no load_identity, which would refuse a revoked folder): mTLS with FOLDER's
cert.pem and key.pem, peer mode like an edge. Every 0.25 s it sends an ingest query on EDGE's key
(a payload that is no chunk: the cloud answers it with a refusal, which proves the query got
through the router) and prints one line, `probe <unix time> <1 if answered else 0> <cloud stats
received so far>`, flushed, so the test can follow it live. With --serve (FOLDER: the cloud's) it
answers every ingest query and publishes cloud statistics, as the cloud would, behind a router.
"""
import dataclasses
import os
import sys
import threading
import time

import zenoh

from selfdreamer.protocol import keys
from selfdreamer.protocol.session import SessionSpec
from selfdreamer.protocol.transport import zenoh_config


def main() -> int:
    endpoint, folder, run, edge, seconds = sys.argv[1:6]
    spec = SessionSpec(mode="peer", connect=(endpoint,), tls_root_ca=os.path.join(folder, "ca.pem"),
                       tls_certificate=os.path.join(folder, "cert.pem"),
                       tls_private_key=os.path.join(folder, "key.pem"), tls_mtls=True, gossip=False)
    stats = [0]
    lock = threading.Lock()

    def on_stats(_sample) -> None:
        with lock:
            stats[0] += 1

    zenoh.init_log_from_env_or("error")
    if edge == "--serve":                    # a client, as the cloud behind a router (peers do not route)
        return serve(dataclasses.replace(spec, mode="client"), run, float(seconds))
    with zenoh.open(zenoh_config(spec)) as session:
        session.declare_subscriber(keys.cloud_stats(run), on_stats)
        end = time.monotonic() + float(seconds)
        while time.monotonic() < end:
            t = time.time()
            answered = any(True for _ in session.get(keys.ingest(run, edge), payload=b"not a chunk", timeout=1.0))
            with lock:
                seen = stats[0]
            print(f"probe {t:.3f} {int(answered)} {seen}", flush=True)
            time.sleep(0.25)
    return 0


def serve(spec, run, seconds) -> int:
    def answer(query) -> None:
        with query:
            query.reply_err(b"rejected: not a chunk")
    with zenoh.open(zenoh_config(spec)) as session:
        session.declare_queryable(keys.ingest_all(run), answer)
        print("serving", flush=True)
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            session.put(keys.cloud_stats(run), b"stats")
            time.sleep(0.25)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""A rogue holding edge-2's identity that attacks the others' shares (tests/test_one_bad_edge_stack.py).

    python tests/rogue_flooder.py ENDPOINT IDENTITY_DIR RUN SECONDS OUT.json

For SECONDS, through a raw zenoh session with the certificate, as issue 19's attack did:
- finding 3: floods its own ingest key with valid full-episode chunks, 16 queries open at all times;
- finding 7: uploads, on its own key, a chunk whose episode id is in edge-1's namespace;
- finding 1: answers every eval request with 4 returns of 33,333 claiming policy version 999;
- finding 5: 4 threads query `weights/latest` for a full snapshot without pause.
It writes what it got.
"""
import dataclasses
import json
import sys
import threading
import time

import numpy as np
import zenoh

from selfdreamer.benchmarks.ingest import synthetic_chunks
from selfdreamer.common.config.net import identity_kwargs
from selfdreamer.common.identity import load_identity
from selfdreamer.protocol import Ack, EvalRequest, EvalResult, ProtocolError, WeightsQuery, decode, encode, keys
from selfdreamer.protocol.session import SessionSpec
from selfdreamer.protocol.transport import zenoh_config


def main() -> int:
    endpoint, folder, run, seconds, out_path = sys.argv[1:6]
    me = load_identity(folder)
    spec = SessionSpec(mode="peer", connect=(endpoint,), **identity_kwargs(me))
    seen = {"identity": me.name, "stored": 0, "busy": 0, "other": 0, "namespace_ack": None,
            "eval_answers": 0, "latest_ok": 0, "latest_ok_bytes": 0, "latest_err": 0, "latest_errors": []}
    lock = threading.Lock()
    end = time.monotonic() + float(seconds)
    blobs = synthetic_chunks(run, me.name, 200, 501, 2, seed=11)

    with zenoh.open(zenoh_config(spec)) as session:
        def on_eval(sample):
            try:
                req = decode(sample.payload.to_bytes(), expect=EvalRequest)
            except ProtocolError:
                return
            res = EvalResult(run, me.name, req.request_id, 999, req.env_step,
                             np.full(4, 33_333.0, np.float32), np.zeros(0, np.float32))
            session.put(keys.eval_result(run, me.name), encode(res))
            with lock:
                seen["eval_answers"] += 1

        session.declare_subscriber(keys.eval_request(run), on_eval)

        def flood(offset):
            i = offset
            while time.monotonic() < end:
                blob = blobs[i % len(blobs)]
                status = "other"
                for r in session.get(keys.ingest(run, me.name), payload=blob, timeout=10.0):
                    if r.ok is not None:
                        try:
                            status = decode(r.ok.payload.to_bytes(), expect=Ack).status
                        except ProtocolError:
                            pass
                    elif r.err.payload.to_bytes().startswith(b"busy"):
                        status = "busy"
                with lock:
                    key = status if status in ("stored", "busy") else "other"
                    seen[key] += 1
                if status == "stored":
                    i += 16
                # a refused query is asked again at once: a flood

        def latest():
            query = encode(WeightsQuery(run_id=run, edge_id=me.name, held_version=-1))
            while time.monotonic() < end:
                for r in session.get(keys.weights_latest(run), payload=query, timeout=5.0):
                    with lock:
                        if r.ok is not None:
                            seen["latest_ok"] += 1
                            seen["latest_ok_bytes"] += len(r.ok.payload.to_bytes())
                        else:
                            seen["latest_err"] += 1
                            text = r.err.payload.to_bytes()[:40].decode("latin-1")
                            if text not in seen["latest_errors"] and len(seen["latest_errors"]) < 5:
                                seen["latest_errors"].append(text)

        stolen = decode(blobs[0])
        stolen = encode(dataclasses.replace(stolen, episode_id="edge-1-000000000000"))
        for r in session.get(keys.ingest(run, me.name), payload=stolen, timeout=10.0):
            if r.ok is not None:
                ack = decode(r.ok.payload.to_bytes(), expect=Ack)
                seen["namespace_ack"] = [ack.status, ack.reason]
        threads = [threading.Thread(target=flood, args=(k,)) for k in range(16)]
        threads += [threading.Thread(target=latest) for _ in range(4)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
    with open(out_path, "w") as fh:
        json.dump(seen, fh)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""An edge that lies in its statistics (tests/test_dashboard_trust.py runs it).

    python tests/stats_liar.py ENDPOINT RUN OWN_ID SECONDS [IDENTITY_DIR]

Through a raw zenoh session (with IDENTITY_DIR: that edge's certificate over TLS), it publishes, on
its OWN edge-stats key for SECONDS, EdgeStats that name another edge (edge-1, with absurd counters)
and a phantom edge-77, plus well-formed statistics of its own; a dashboard must list only what the
key's owner says about itself.
"""
import sys
import time

import zenoh

sys.path.insert(0, __file__.rsplit("/", 1)[0])
from selfdreamer.common.config.net import identity_kwargs  # noqa: E402
from selfdreamer.common.identity import load_identity  # noqa: E402
from selfdreamer.protocol import EdgeStats, encode, keys  # noqa: E402
from selfdreamer.protocol.session import SessionSpec  # noqa: E402
from selfdreamer.protocol.transport import zenoh_config  # noqa: E402


def main() -> int:
    endpoint, run, own, seconds = sys.argv[1:5]
    tls = identity_kwargs(load_identity(sys.argv[5])) if len(sys.argv) > 5 else {}
    spec = SessionSpec(mode="client", connect=(endpoint,), **tls)
    lies = [EdgeStats(run_id=run, edge_id="edge-1", time=time.time(), returns=[[100, 33333.0, 999999, 1]],
                      counters={"policy_version": 999999.0, "episodes": 424242.0, "mask_period": 7.0, "steps": 1.0}),
            EdgeStats(run_id=run, edge_id="edge-77", time=time.time(), returns=[],
                      counters={"policy_version": 5.0, "steps": 1.0})]
    with zenoh.open(zenoh_config(spec)) as session:
        key = keys.edge_stats(run, own)            # session.put, as the real edges' transport does
        end, n = time.monotonic() + float(seconds), 0
        while time.monotonic() < end:
            for lie in lies:
                session.put(key, encode(lie))
            session.put(key, encode(EdgeStats(run_id=run, edge_id=own, time=time.time(), returns=[],
                                     counters={"policy_version": 3.0, "steps": float(10 * n), "mask_period": 2.0})))
            n += 1
            time.sleep(0.2)
    print(f"stats_liar: {n} rounds sent", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())

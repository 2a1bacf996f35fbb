"""`selfdreamer-edge`: one edge device of Algorithm 1, talking to the cloud over Zenoh.

    selfdreamer-edge --server tcp/HOST:PORT [--task cheetah_run | gym:ID | module.path:factory]
                     [--mask-period 2] [--edge-id ID]
                     [--seed S] [--episodes N] [--outbox DIR] [--background DIR] [--preset P]
                     [--config FILE] [--set key=value ...] [--run-id ID] [--deadline S]
                     [--summary FILE] [--secure DIR/edges/<edge-id>]

--task: a DMC task, a Gymnasium env (`gym:InvertedPendulum-v5`; `pip install 'selfdreamer[gym]'`)
or your own (`mypkg.robot:make_env`, a function returning a Gymnasium env; edge/gym_tasks.py). The
same loop from Python, without this CLI: `from selfdreamer.edge import Edge` (edge/api.py).

The model architecture comes from the same --preset/--config/--set as the cloud's: the edge
builds its Policy from it and checks every weights message's fingerprint against its own, so a
mismatch is refused with an error that names both fingerprints (no silent misbehaviour).

Zenoh: a peer session without a listener, connected to --server (a router: the cloud's embedded one
or a stand-alone deploy/router.py). It opens at once even when the router is down and reconnects by
itself; chunks wait in the outbox meanwhile. Useful settings (--set): edge.step_hz (keep a real
device's control rate), edge.max_cloud_lag (pause between episodes while the learner owes more
updates than this, keeping the train ratio in wall-clock time; the owed updates are read once the
cloud's statistics count the edge's last episode, at most 15 s after it), edge.nice (0-19: lower this
process's priority, so that a learner on the same machine gets the cores first; the stacks set
10), edge.in_flight, edge.chunk_steps,
edge.outbox_max_bytes (back-pressure bound; at most what the outbox's disk holds at start),
edge.retry_min_s / edge.retry_max_s (the back-off of uploads, and of outbox writes on a full disk),
edge.stats_every_s.

--secure DIR/edges/<edge-id> (a folder made by `selfdreamer-secure`): mTLS with the edge's
certificate, whose common name is the edge id (a different --edge-id is refused), a tls/ or quic/
--server, and only weights signed by the cloud's key (DIR/.../weights-verify.pem) with versions
above the last accepted one (kept in <outbox>/weights-version.json) are acted on.

Exit status: 0 when done (with --episodes N: all N training episodes acknowledged), 1 when the
deadline passed or a signal stopped it first (the reason and the episodes saved are printed; an
episode counts as saved once every chunk is in the outbox), 2 for a usage or config error,
3 when chunks were rejected by the cloud (they are in <outbox>/quarantine).
"""
from __future__ import annotations

import argparse
import json
import logging
import os
import signal
import sys
import threading

from selfdreamer.common.config import ConfigError, cli
from selfdreamer.protocol import ProtocolError
from selfdreamer.protocol.session import TransportError

from .api import Edge                 # the edge's parts: api.py (the Python API), process.py (its wiring)

log = logging.getLogger("selfdreamer.edge")


def parse_args(argv=None) -> argparse.Namespace:
    ap = cli.parser("selfdreamer-edge", __doc__.split("\n\n")[0])
    ap.add_argument("--server", "--connect", dest="server", metavar="ENDPOINT",
                    help="the router to connect to (edge.server; default: tcp/127.0.0.1:7447); "
                         "--connect is the same")
    ap.add_argument("--task", help="env.task: a DMC task (default: cheetah_run), gym:ID (a Gymnasium env, "
                    "e.g. gym:InvertedPendulum-v5) or module.path:factory (your own); must match the cloud's")
    ap.add_argument("--mask-period", type=int, metavar="P", help="keep every P-th frame (env.mask_period; default: 2)")
    ap.add_argument("--edge-id", help="unique id of this edge (default: edge-<hostname>, or the --secure certificate's)")
    ap.add_argument("--seed", type=_seed, help="environment and exploration seed, or 'auto' for one derived "
                    "from the edge id, so that replicas differ (default: train.seed)")
    ap.add_argument("--episodes", type=int, help="run N training episodes, exit once all are acknowledged")
    ap.add_argument("--outbox", help="outbox folder (default: $XDG_DATA_HOME/selfdreamer/outbox/<run>/<edge>, "
                                         "i.e. ~/.local/share/...: it must outlive a reboot)")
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
    values = cli.flag_values(args, cli.EDGE_FLAGS, seed=None if args.seed == "auto" else args.seed)
    if args.background:
        values.update({"env.natural_background": True, "env.background_dir": args.background})
    return cli.config_from_args(args, values)


def main(argv=None) -> int:
    args = parse_args(argv)
    cli.setup_logging(args.log_level)
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    try:
        cfg = build_config(args)
        if cfg.edge.nice:
            os.nice(cfg.edge.nice)            # the learner on this machine gets the cores first
        edge = Edge(cfg=cfg, seed=args.seed, stop=stop)   # config, identity, env, then the session
    except (ConfigError, ProtocolError, ValueError, TransportError, OSError) as exc:
        return cli.fail("selfdreamer-edge", exc)
    except Exception as exc:
        log.exception("edge failed to start")
        print(f"selfdreamer-edge: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 1
    status = 1
    try:
        status = edge.run()
        if stop.is_set() and status == 0 and edge.cfg.edge.episodes > 0:
            status = 1
    except Exception as exc:
        log.exception("edge failed")
        print(f"selfdreamer-edge: {type(exc).__name__}: {exc}", file=sys.stderr)
    finally:
        if args.summary:
            _write_json(args.summary, edge.summary(status))
        edge.close()
    return status


def _write_json(path: str, obj) -> None:
    tmp = f"{path}.tmp"
    with open(tmp, "w") as fh:
        json.dump(obj, fh)
    os.replace(tmp, path)


if __name__ == "__main__":
    raise SystemExit(main())

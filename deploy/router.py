"""A stand-alone Zenoh router (zenohd is not on PyPI; a Python session in router mode does the job).

    python -m selfdreamer.deploy.router --listen tcp/0.0.0.0:7447 [--connect tcp/other:7447 ...]

Use it when the router runs apart from the cloud: `selfdreamer-cloud --connect tcp/HOST:7447` and
`selfdreamer-edge --server tcp/HOST:7447`. Several routers joined with --connect form a mesh.
SIGTERM/SIGINT close the session cleanly.
"""
from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading
import time

from selfdreamer.protocol.transport import SessionSpec, Transport, TransportError


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--listen", nargs="+", required=True, help="endpoints, e.g. tcp/127.0.0.1:7447")
    ap.add_argument("--connect", nargs="*", default=[], help="other routers of the mesh")
    ap.add_argument("--shared-memory", action="store_true", help="allow zenoh shared memory (same host)")
    ap.add_argument("--max-message-bytes", type=int, default=64 << 20)
    ap.add_argument("--tls-root-ca", default="", help="PEM: CA of the other routers (tls/quic --connect)")
    ap.add_argument("--tls-certificate", default="", help="PEM: this router's certificate (tls/quic --listen)")
    ap.add_argument("--tls-private-key", default="", help="PEM: its private key")
    ap.add_argument("--tls-mtls", action="store_true", help="accept only clients with a CA-signed certificate")
    ap.add_argument("--deadline", type=float, default=0.0, help="exit after this many seconds (0 = never)")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, stream=sys.stderr, format="%(asctime)s %(levelname)s router: %(message)s")
    try:
        spec = SessionSpec(mode="router", listen=tuple(args.listen), connect=tuple(args.connect),
                           shared_memory=args.shared_memory, max_message_bytes=args.max_message_bytes,
                           tls_root_ca=args.tls_root_ca, tls_certificate=args.tls_certificate,
                           tls_private_key=args.tls_private_key, tls_mtls=args.tls_mtls)
    except TransportError as exc:
        print(f"router: {exc}", file=sys.stderr)
        return 2
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    end = time.monotonic() + args.deadline if args.deadline > 0 else float("inf")
    with Transport.open(spec):
        logging.info("routing on %s (mesh: %s)", args.listen, args.connect or "none")
        while not stop.is_set() and time.monotonic() < end:
            stop.wait(0.5)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""A stand-alone Zenoh router (zenohd is not on PyPI; a Python session in router mode does the job).

    selfdreamer-router --listen tcp/0.0.0.0:7447 [--connect tcp/other:7447 ...] [--secure DIR/cloud]
    (or python -m selfdreamer.deploy.router ...)

Use it when the router runs apart from the cloud: `selfdreamer-cloud --connect tcp/HOST:7447` and
`selfdreamer-edge --server tcp/HOST:7447`. Several routers joined with --connect form a mesh.
SIGTERM/SIGINT close the session cleanly.

`--secure DIR/cloud` (from `selfdreamer-secure init`): mTLS with the cloud's certificate and the
access control generated from the identities in DIR/cloud (default deny, protocol/acl.py); every
endpoint must be tls/ or quic/. The cloud then joins with `--connect tls/HOST:7447 --secure DIR/cloud`.
The router reads only ca.pem, cert.pem, key.pem, edges/, readers/ and revoked.json there, never the
weights keys: copy DIR/cloud to the router's machine without weights-signing.pem. A change of
revoked.json, edges/ or readers/ is applied within a few seconds (the router reopens; its clients
reconnect), no restart needed (common/admission.py).
"""
from __future__ import annotations

import logging
import signal
import threading
import time

from selfdreamer.protocol.transport import SessionSpec, Transport, TransportError


def main(argv=None) -> int:
    from selfdreamer.common.config import cli
    from selfdreamer.common.config.validate import check_endpoint
    ap = cli.parser("selfdreamer-router", __doc__.split("\n\n")[0])
    ap.add_argument("--listen", nargs="+", required=True, help="endpoints, e.g. tcp/127.0.0.1:7447")
    ap.add_argument("--connect", nargs="*", default=[], help="other routers of the mesh")
    ap.add_argument("--shared-memory", action="store_true", help="allow zenoh shared memory (same host)")
    ap.add_argument("--max-message-bytes", type=int, default=64 << 20)
    ap.add_argument("--tls-root-ca", default="", help="PEM: CA of the other routers (tls/quic --connect)")
    ap.add_argument("--tls-certificate", default="", help="PEM: this router's certificate (tls/quic --listen)")
    ap.add_argument("--tls-private-key", default="", help="PEM: its private key")
    ap.add_argument("--tls-mtls", action="store_true", help="accept only clients with a CA-signed certificate")
    ap.add_argument("--secure", metavar="DIR", default="", help="the cloud's identity folder (DIR/cloud): mTLS "
                    "and access control from its identities; replaces the --tls-* options")
    ap.add_argument("--deadline", type=float, default=0.0, help="exit after this many seconds (0 = never)")
    cli.add_log_level(ap)
    args = ap.parse_args(argv)
    cli.setup_logging(args.log_level, name="router")
    try:
        for ep in (*args.listen, *args.connect):
            check_endpoint("--listen" if ep in args.listen else "--connect", ep)
        tls = dict(tls_root_ca=args.tls_root_ca, tls_certificate=args.tls_certificate,
                   tls_private_key=args.tls_private_key, tls_mtls=args.tls_mtls)
        if args.secure:
            tls = secure_settings(args.secure, [*args.listen, *args.connect], [k for k, v in tls.items() if v])
        spec = SessionSpec(mode="router", listen=tuple(args.listen), connect=tuple(args.connect),
                           shared_memory=args.shared_memory, max_message_bytes=args.max_message_bytes, **tls)
    except (TransportError, ValueError) as exc:
        return cli.fail("selfdreamer-router", exc)
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    end = time.monotonic() + args.deadline if args.deadline > 0 else float("inf")
    with Transport.open(spec):
        logging.info("routing on %s (mesh: %s)", args.listen, args.connect or "none")
        while not stop.is_set() and time.monotonic() < end:
            stop.wait(0.5)
    return 0


def secure_settings(folder: str, endpoints: list[str], tls_given: list[str]) -> dict:
    """SessionSpec settings of --secure: the cloud identity's mTLS and the generated access control,
    re-read when the folder changes. The weights keys are neither read nor needed."""
    from selfdreamer.common.admission import AdmissionWatch, access_control_json
    from selfdreamer.common.config.net import check_secure_endpoints, identity_kwargs
    from selfdreamer.common.identity import load_identity
    if tls_given:
        raise ValueError(f"--secure replaces the --tls-* options; remove --{tls_given[0].replace('_', '-')}")
    ident = load_identity(folder, signing=False)
    if ident.role != "cloud":
        raise ValueError(f"--secure: {folder} holds the {ident.role} identity {ident.name!r}; "
                         "the router needs DIR/cloud")
    check_secure_endpoints("--listen/--connect", endpoints)
    acl = access_control_json(ident)
    logging.info("access control: default deny; edges %s; readers %s", ", ".join(ident.edges) or "none",
                 ", ".join(ident.readers) or "none")
    return {**identity_kwargs(ident), "access_control": acl,
            "access_control_reload": AdmissionWatch(ident.folder, acl, ident.common_name)}


if __name__ == "__main__":
    raise SystemExit(main())

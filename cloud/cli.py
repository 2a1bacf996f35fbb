"""`selfdreamer-cloud`: the learner, with an embedded Zenoh router by default.

    selfdreamer-cloud --workers 4 [--listen tcp/127.0.0.1:7447] [--connect ENDPOINT ...]
                      [--algo selfdreamer|dreamerpro|dreamer|tpc] [--preset P] [--config FILE]
                      [--set key=value ...] [--logdir DIR] [--device cpu|cuda] [--run-id ID]
                      [--deadline S] [--secure DIR/cloud]

Topology: without --connect this process IS the router (mode "router", listening on --listen,
loopback by default): nothing else to install. With --connect it joins existing routers as a
client (a router mesh across machines), retrying while none answers. Edges are peers without a
listener that connect to the router (`selfdreamer-edge --server`).

Restarting with the same --logdir resumes the run: the replay is rebuilt from <logdir>/store and the
learner from <logdir>/checkpoint.pt. SIGTERM/SIGINT stop it cleanly (final checkpoint, session
closed). Exit status 0 on a clean stop, 2 for a usage or config error, 1 otherwise.

--secure DIR/cloud (a folder made by `selfdreamer-secure init`): mTLS with the cloud's certificate,
the embedded router's access control generated from the identities in DIR/cloud/edges and
DIR/cloud/readers (default deny; see protocol/acl.py), and every weights message signed with
DIR/cloud/weights-signing.pem. Every endpoint must then be tls/ or quic/.
"""
from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading

from selfdreamer.common.config import ConfigError, load_config
from selfdreamer.common.config.net import check_secure_endpoints, session_kwargs
from selfdreamer.protocol.session import TransportError

log = logging.getLogger("selfdreamer.cloud")


def parse_args(argv=None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(prog="selfdreamer-cloud", description=__doc__.splitlines()[0])
    ap.add_argument("--workers", type=int, help="ingest worker processes (cloud.workers), plus "
                    "cloud.batch_workers processes that hold the replay and build batches; 0 = all "
                    "of it in threads of the learner's process")
    ap.add_argument("--listen", help="embedded router endpoint (cloud.listen), e.g. tcp/127.0.0.1:7447")
    ap.add_argument("--connect", nargs="+", help="join these routers as a client instead of embedding one")
    ap.add_argument("--algo", help="agent.algo")
    ap.add_argument("--preset", default="paper", help="config preset (edges must use the same)")
    ap.add_argument("--config", help="YAML config file")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="config override")
    ap.add_argument("--logdir", help="run folder (cloud.logdir): store, checkpoint, metrics.jsonl")
    ap.add_argument("--device", help="cpu or cuda (train.device)")
    ap.add_argument("--run-id", help="run id (transport.run_id)")
    ap.add_argument("--deadline", type=float, help="stop after this many seconds (cloud.deadline_s)")
    ap.add_argument("--secure", metavar="DIR", help="identity folder of `selfdreamer-secure init` (DIR/cloud): "
                    "mTLS, access control, signed weights (transport.secure)")
    ap.add_argument("--log-level", default="INFO")
    return ap.parse_args(argv)


def build_config(args):
    over = list(args.set)
    flag = {"cloud.workers": args.workers, "cloud.listen": args.listen, "agent.algo": args.algo,
            "cloud.logdir": args.logdir, "train.device": args.device, "transport.run_id": args.run_id,
            "cloud.deadline_s": args.deadline, "transport.secure": args.secure}
    over += [f"{k}={v}" for k, v in flag.items() if v is not None]
    if args.connect:
        over.append("cloud.connect=" + ",".join(args.connect))
    return load_config(args.preset, file=args.config, overrides=over)


def load_cloud_identity(folder: str):
    """The cloud's identity of --secure, checked: role, and a signing key that matches its public half."""
    from selfdreamer.common.identity import load_identity
    ident = load_identity(folder)
    if ident.role != "cloud":
        raise ValueError(f"transport.secure: {folder} holds the identity {ident.name!r} ({ident.role}); "
                         "the cloud needs DIR/cloud")
    return ident


def make_signer(ident):
    """The weights signer (load_identity has checked that it pairs with the edges' public key)."""
    from selfdreamer.protocol.signing import Signer, load_signing_key
    signer = Signer(load_signing_key(ident.signing_key))
    log.info("weights are signed with key %s", signer.key_id)
    return signer


def session_spec(cfg, ident=None):
    """Client of --connect routers, or the embedded router; with an identity, mTLS and access control."""
    from selfdreamer.protocol.session import SessionSpec
    kw = session_kwargs(cfg.transport, ident)
    if cfg.cloud.connect:
        if ident is not None:
            check_secure_endpoints("cloud.connect", cfg.cloud.connect)
        return SessionSpec(mode="client", connect=tuple(cfg.cloud.connect), **kw)
    # transport.listen adds endpoints (e.g. tls/... beside tcp/...); transport.connect joins a router mesh
    listen = (cfg.cloud.listen, *cfg.transport.listen)
    if ident is not None:
        check_secure_endpoints("cloud.listen", (*listen, *cfg.transport.connect))
        kw["access_control"] = router_access_control(ident)
    return SessionSpec(mode="router", listen=listen, connect=tuple(cfg.transport.connect), **kw)


def router_access_control(ident) -> str:
    """The router's access control (JSON) from the identities the cloud's folder lists."""
    import json
    from selfdreamer.protocol.acl import access_control
    log.info("access control: default deny; edges %s; readers %s", ", ".join(ident.edges) or "none",
             ", ".join(ident.readers) or "none")
    return json.dumps(access_control(ident.edges, ident.readers))


def main(argv=None) -> int:
    args = parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(), stream=sys.stderr,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        cfg = build_config(args)
        from selfdreamer.protocol import keys
        keys.check_id("run_id", cfg.transport.run_id)
        for name, least in (("workers", 0), ("batch_workers", 0), ("prefetch", 1)):
            if getattr(cfg.cloud, name) < least:
                raise ValueError(f"cloud.{name}: must be >= {least}, got {getattr(cfg.cloud, name)}")
        ident = load_cloud_identity(cfg.transport.secure) if cfg.transport.secure else None
        spec = session_spec(cfg, ident)
        signer = make_signer(ident) if ident is not None else None
    except (ConfigError, ValueError, TransportError) as exc:
        print(f"selfdreamer-cloud: {exc}", file=sys.stderr)
        return 2
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())

    from selfdreamer.protocol.transport import Transport
    from .server import CloudServer
    server = None
    try:
        with Transport.open(spec, stop) as net:
            log.info("zenoh %s session: listen %s connect %s", spec.mode, list(spec.listen), list(spec.connect))
            server = CloudServer(cfg, net, cfg.cloud.logdir, cfg.train.device, cfg.cloud.workers, stop,
                                 deadline_s=cfg.cloud.deadline_s, signer=signer)
            try:
                return server.run()
            finally:
                server.close()
    except TransportError as exc:
        print(f"selfdreamer-cloud: {exc}", file=sys.stderr)
        return 1 if not stop.is_set() else 0
    except Exception as exc:
        log.exception("cloud failed")
        print(f"selfdreamer-cloud: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    raise SystemExit(main())

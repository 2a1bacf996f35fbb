"""`selfdreamer-cloud`: the learner, with an embedded Zenoh router by default.

    selfdreamer-cloud --workers 4 [--listen tcp/127.0.0.1:7447] [--connect ENDPOINT ...]
                      [--algo selfdreamer|dreamerpro|dreamer|tpc] [--preset paper|small|debug]
                      [--config FILE] [--set key=value ...] [--task TASK] [--logdir DIR] [--new-run]
                      [--device cpu|cuda] [--run-id ID] [--deadline S] [--secure DIR/cloud] [--learners N]
    selfdreamer-cloud config [--preset P] [--set key=value ...]     the resolved config, as YAML
    torchrun --nproc-per-node G -m selfdreamer.cloud.cli --device cuda ...   one learner rank per GPU

Topology: without --connect this process IS the router (mode "router", listening on --listen,
loopback by default): nothing else to install. With --connect it joins existing routers as a
client (a router mesh across machines), retrying while none answers. Edges are peers without a
listener that connect to the router (`selfdreamer-edge --server`).

Restarting with the same --logdir resumes the run: the replay is rebuilt from <logdir>/store and the
learner from <logdir>/checkpoint.pt, with the run's saved config.yaml; options that would change
what it learns (architecture, task, algorithm, batch, ...) are refused with the list of keys,
allowed ones (steps, device, workers, logging, ...) are recorded in config-history.yaml
(common/config/resume.py). --new-run starts over. SIGTERM/SIGINT stop it cleanly (final checkpoint, session
closed). Exit status 0 on a clean stop, 2 for a usage or config error, 1 otherwise.

--secure DIR/cloud (a folder made by `selfdreamer-secure init`): mTLS with the cloud's certificate,
the embedded router's access control generated from the identities in DIR/cloud/edges and
DIR/cloud/readers (default deny; see protocol/acl.py), and every weights message signed with
DIR/cloud/weights-signing.pem. Every endpoint must then be tls/ or quic/.

--learners N (cloud.learners): N data-parallel learner ranks (ranks.py). This process is rank 0:
it starts ranks 1..N-1 as this same program on 127.0.0.1 and alone opens the Zenoh session,
ingests, publishes and checkpoints; the others only sample, train and write their own stats rows
to <logdir>/ranks/<rank>/metrics.jsonl (follower.py). Under torchrun (RANK and WORLD_SIZE set) every process runs this program, the
group is torchrun's and rank 0's resolved config is handed to the rest. A rank that dies stops the
group: exit 1 with one line naming the rank; a restart resumes from the last checkpoint. Before
training every rank checks that it sees rank 0's store at its own --logdir (storetoken.py: a
token rank 0 writes there at start; across machines --logdir must be on a shared filesystem);
when one does not, every rank exits 1 with one line naming the path.
"""
from __future__ import annotations

import argparse
import logging
import os
import signal
import sys
import threading
import time

from selfdreamer.common.config import ConfigError, check_device
from selfdreamer.common.config import cli
from selfdreamer.common.runlock import RunLock
from selfdreamer.protocol.transport import Transport, TransportError   # zenoh: no torch

log = logging.getLogger("selfdreamer.cloud")


def parse_args(argv=None) -> argparse.Namespace:
    ap = cli.parser("selfdreamer-cloud", __doc__.split("\n\n")[0])
    ap.add_argument("--workers", type=int, help="ingest worker processes (cloud.workers, default 4), plus "
                    "cloud.batch_workers processes that hold the replay and build batches; 0 = all "
                    "of it in threads of the learner's process")
    ap.add_argument("--listen", metavar="ENDPOINT",
                    help="embedded router endpoint (cloud.listen; default: tcp/127.0.0.1:7447)")
    ap.add_argument("--connect", nargs="+", metavar="ENDPOINT",
                    help="join these routers as a client instead of embedding one (cloud.connect)")
    ap.add_argument("--task", help="the task the edges run (env.task; default: cheetah_run; gym:ID and "
                    "module.path:factory by name alone: the cloud builds no env); other chunks are refused")
    ap.add_argument("--logdir", help="run folder (cloud.logdir; default: runs/default): store, checkpoint, "
                    "metrics.jsonl; an existing one is resumed with its saved config")
    ap.add_argument("--new-run", action="store_true", help="start over: move an existing --logdir aside "
                    "(<logdir>.prev-<time>) instead of resuming it")
    ap.add_argument("--deadline", type=float, help="stop after this many seconds (cloud.deadline_s)")
    ap.add_argument("--secure", metavar="DIR", help="identity folder of `selfdreamer-secure init` (DIR/cloud): "
                    "mTLS, access control, signed weights (transport.secure)")
    ap.add_argument("--learners", type=int, metavar="N", help="data-parallel learner ranks (cloud.learners, "
                    "default 1): this process is rank 0 and starts N-1 more on 127.0.0.1; global batch "
                    "N x train.batch. Under torchrun the ranks are torchrun's")
    cli.add_config_args(ap, algo=True, device=True)
    return ap.parse_args(argv)


def flag_values(args, placement=None) -> dict:
    """Typed values of the flags (None: not given); under torchrun (`placement`, a ranks.Placement)
    cloud.learners is its WORLD_SIZE."""
    learners = args.learners
    if placement is not None:
        if learners is not None and learners != placement.world:
            raise ConfigError(f"cloud.learners: --learners {learners} but torchrun started {placement.world} "
                              f"ranks (WORLD_SIZE) (allowed: {placement.world}, or leave --learners out)")
        learners = placement.world
    return cli.flag_values(args, cli.CLOUD_FLAGS, connect=tuple(args.connect) if args.connect else None,
                           learners=learners)


def build_config(args, placement=None):
    cfg = cli.config_from_args(args, flag_values(args, placement))
    if placement is not None and cfg.cloud.learners != placement.world:
        raise ConfigError(f"cloud.learners: {cfg.cloud.learners} but torchrun started {placement.world} ranks "
                          f"(WORLD_SIZE) (allowed: {placement.world})")
    return cfg


def run_config(args, cfg, placement=None):
    """The config this start runs with: `cfg` for a new run, or the resumed run's (refusing what may not change)."""
    from selfdreamer.common.config.resume import Command, open_run
    values = {**flag_values(args, placement), **cli.flag_values(args, cli.CONFIG_FLAGS)}
    command = Command(args.preset, args.config or None, values, tuple(args.set))
    return open_run(cfg.cloud.logdir, cfg, command, program="selfdreamer-cloud", new_run=args.new_run)


def print_config(argv) -> int:
    """`selfdreamer-cloud config [--preset ...] [--set ...]`: the resolved config as YAML."""
    import yaml
    from selfdreamer.common.config import config_to_dict
    ap = cli.parser("selfdreamer-cloud config", "Print the resolved config (YAML) and exit.")
    ap.add_argument("--task")
    cli.add_config_args(ap, algo=True, device=True)
    args = ap.parse_args(argv)
    try:
        cfg = cli.config_from_args(args, {"env.task": args.task})
    except ConfigError as exc:
        return cli.fail("selfdreamer-cloud", exc)
    sys.stdout.write(yaml.safe_dump(config_to_dict(cfg), sort_keys=False))
    return 0


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["config"]:
        return print_config(argv[1:])
    args = parse_args(argv)
    from .placement import from_env                  # no torch yet: bad input is refused before it loads
    try:
        placement = from_env()                       # torchrun's ranks, or a rank our rank 0 spawned
    except ValueError as exc:
        return cli.fail("selfdreamer-cloud", exc)
    if placement is not None and placement.world == 1:
        placement = None                             # torchrun with one process: a cloud alone
    if placement is not None and placement.rank > 0:
        cli.setup_logging(args.log_level, name=f"rank{placement.rank} %(name)s")
        return follower_main(args, placement)
    cli.setup_logging(args.log_level)
    lock = None
    try:
        cfg = build_config(args, placement)          # everything is checked before anything is written
        check_device(cfg.train.device)
        from . import ranks, storetoken              # torch, once the config is known to be good
        ranks.check_devices(cfg.train.device, placement.local_world if placement else cfg.cloud.learners)
        from .session import load_cloud_identity, make_signer, session_spec
        ident = load_cloud_identity(cfg.transport.secure) if cfg.transport.secure else None
        spec = session_spec(cfg, ident)
        signer = make_signer(ident) if ident is not None else None
        lock = RunLock(cfg.cloud.logdir, "selfdreamer-cloud")   # one program per run folder
        cfg, resumed = run_config(args, cfg, placement)
        if args.new_run:
            lock.renew()                             # the old folder (and its lock) moved aside
        ranks.check_devices(cfg.train.device, placement.local_world if placement else cfg.cloud.learners)
        if resumed:
            log.info("resuming the run in %s with its saved config.yaml", cfg.cloud.logdir)
        store_root = os.path.join(cfg.cloud.logdir, "store")
        token = storetoken.write_token(store_root) if cfg.cloud.learners > 1 else None   # the ranks check it
    except (ConfigError, ValueError, TransportError, OSError) as exc:
        if lock is not None:
            lock.release()
        return cli.fail("selfdreamer-cloud", exc)
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    device = ranks.rank_device(cfg.train.device, placement.local_rank if placement else 0, cfg.cloud.learners)

    from .checkpoint import CheckpointError
    from .server import CloudServer
    server = group = None
    clean = False
    try:
        if cfg.cloud.learners > 1:
            group = ranks.start(cfg.cloud.learners, argv, device, cfg.cloud.learner_timeout_s,
                                on_failure=lambda _: stop.set(), placement=placement)
            group.share_config(cfg)
            storetoken.agree(group, store_root, token, storetoken.wait_of(cfg))   # NotShared: every rank stops
        with Transport.open(spec, stop) as net:
            log.info("zenoh %s session: listen %s connect %s", spec.mode, list(spec.listen), list(spec.connect))
            server = CloudServer(cfg, net, cfg.cloud.logdir, device, cfg.cloud.workers, stop,
                                 deadline_s=cfg.cloud.deadline_s, signer=signer, group=group)
            try:
                code = server.run()
                clean = True
                return code
            finally:
                server.close()
    except storetoken.NotShared as exc:            # the other ranks stop too, each with this line
        clean = True
        print(f"selfdreamer-cloud: {exc}", file=sys.stderr, flush=True)
        return 1
    except ranks.RankFailure as exc:
        return rank_failed(group, str(exc))
    except TransportError as exc:
        if group is not None and group.failure:
            return rank_failed(group, group.failure)
        print(f"selfdreamer-cloud: {exc}", file=sys.stderr)
        return 1 if not stop.is_set() else 0
    except CheckpointError as exc:                 # no readable checkpoint: refuse rather than start over
        return cli.fail("selfdreamer-cloud", exc)
    except Exception as exc:
        failure = wait_failure(group, 2.0) if group is not None and isinstance(exc, RuntimeError) else None
        if failure:                                # a collective raised because a rank died
            return rank_failed(group, failure)
        log.exception("cloud failed")
        print(f"selfdreamer-cloud: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 1
    finally:
        if group is not None:
            group.close(clean=clean)
        lock.release()


def first_line(exc: BaseException) -> str:
    return (str(exc).strip().splitlines() or [type(exc).__name__])[0][:300]


def wait_failure(group, timeout: float) -> str | None:
    """The death of a spawned rank, if the watchdog sees one within `timeout` (it polls every 0.2 s)."""
    end = time.monotonic() + timeout
    while group.children is not None and group.failure is None and time.monotonic() < end:
        time.sleep(0.05)
    return group.failure


def rank_failed(group, message: str) -> int:
    if group is not None and group.children is not None:
        group.children.reported = True
    print(f"selfdreamer-cloud: {message}", file=sys.stderr, flush=True)
    return 1


def follower_main(args, placement) -> int:
    """A learner rank > 0 (spawned by rank 0, or by torchrun): no session, training and its stats rows only."""
    from . import ranks
    from .storetoken import NotShared
    for sig in (signal.SIGTERM, signal.SIGINT):      # rank 0 decides when the group stops
        signal.signal(sig, signal.SIG_IGN)
    ranks.watch_parent(f"learner rank {placement.rank}")
    try:
        cfg = build_config(args, placement)          # its timeout and device; the run's config comes from rank 0
        device = ranks.rank_device(cfg.train.device, placement.local_rank, placement.world)
        check_device(device)
    except (ConfigError, ValueError) as exc:
        return cli.fail("selfdreamer-cloud", exc)
    from .follower import check_store, follow
    try:
        group = ranks.Group(placement.rank, placement.world, device, cfg.cloud.learner_timeout_s,
                            local_world=placement.local_world)
        own_logdir, cfg = cfg.cloud.logdir, group.share_config()   # this node's view of the store: its own --logdir
        check_store(cfg, group, own_logdir)
        code = follow(cfg, group, device, own_logdir)
        group.close(clean=True)
        return code
    except NotShared as exc:
        print(f"selfdreamer-cloud: {exc}", file=sys.stderr, flush=True)
        return 1
    except Exception as exc:
        log.debug("learner rank %d failed", placement.rank, exc_info=True)
        print(f"selfdreamer-cloud: learner rank {placement.rank}: {type(exc).__name__}: {first_line(exc)}",
              file=sys.stderr, flush=True)
        return 1


if __name__ == "__main__":
    raise SystemExit(main())

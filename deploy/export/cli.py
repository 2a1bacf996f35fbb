"""`selfdreamer-export`: a run's stored episodes out, in a standard offline-RL format.

    selfdreamer-export minari RUN_LOGDIR --dataset-id selfdreamer/finger_spin-p2-v0 [--padded | --kept]
                       [--out DIR] [--force] [--log-level LEVEL]

RUN_LOGDIR is a `selfdreamer-cloud` or `selfdreamer-train` --logdir (its `store/`), or a
`selfdreamer-launch` logdir (its `cloud/store/`). The dataset goes to `<DIR>/<dataset id>` with
--out DIR, else under Minari's datasets root (MINARI_DATASETS_PATH, else ~/.minari/datasets), where
`minari.load_dataset(ID)` finds it (with --out: `MINARI_DATASETS_PATH=DIR`). Needs the `export`
extra (`pip install 'selfdreamer[export]'`). The run must be stopped: the export holds the run
folder's lock (common/runlock.py) meanwhile, so a live selfdreamer-cloud or selfdreamer-train there
is refused, and one cannot start there during the export. Exit status 0 when written; 2 for a
usage error (no store in RUN_LOGDIR, the run still going, a malformed or existing dataset id
without --force, Minari missing), 1 when the store holds no complete training episode; each error
is one line.
"""
from __future__ import annotations

import argparse
import logging
import os
import sys
from importlib import metadata as importlib_metadata

from selfdreamer.common.config import ConfigError, cli, config_to_dict, load_config
from selfdreamer.common.config.resume import flatten
from selfdreamer.common.runlock import RunLock

from .episodes import NoStore, StoredEpisodes, store_root
from .minari_dataset import BadTarget, NoEpisodes, check_target, datasets_root, write

PROG = "selfdreamer-export"
# the run's config keys that say what the data is (the dataset's metadata["run_config"]; those a run has)
ESSENTIALS = ("preset", "agent.algo", "env.task", "env.mask_period", "env.mask", "env.mask_max_gap",
              "env.action_repeat", "env.image_size", "env.time_limit", "env.natural_background",
              "train.seed", "train.steps", "transport.run_id")


def parse_args(argv=None) -> argparse.Namespace:
    ap = cli.parser(PROG, __doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="format", required=True, metavar="FORMAT", parser_class=cli.Parser)
    m = sub.add_parser("minari", help="a Minari dataset (Farama's format for offline RL datasets)",
                       description="Write the stored training episodes of RUN_LOGDIR as a Minari dataset, "
                                   "episode by episode.")
    m.add_argument("logdir", metavar="RUN_LOGDIR", help="the run's --logdir (its store/, or cloud/store/)")
    m.add_argument("--dataset-id", required=True, metavar="ID",
                   help="Minari dataset id, [NAMESPACE/]NAME-vN, e.g. selfdreamer/finger_spin-p2-v0")
    mode = m.add_mutually_exclusive_group()
    mode.add_argument("--padded", dest="mode", action="store_const", const="padded",
                      help="observations: the padded frames the learner trains on, a masked step showing the "
                           "last kept frame (Algorithm 1) (default)")
    mode.add_argument("--kept", dest="mode", action="store_const", const="kept",
                      help="observations: {image: the kept frame, zeros where masked; kept: 1 or 0} per step")
    m.add_argument("--out", metavar="DIR", help="datasets root to write into (default: MINARI_DATASETS_PATH, "
                   "else ~/.minari/datasets)")
    m.add_argument("--force", action="store_true", help="replace a dataset of the same id")
    cli.add_log_level(m)
    m.set_defaults(mode="padded")
    return ap.parse_args(argv)


def run_metadata(store: str) -> dict:
    """The dataset's metadata from the run's config.yaml beside the store (none when it has none)."""
    path = os.path.join(os.path.dirname(store), "config.yaml")
    out = {"source": os.path.abspath(os.path.dirname(store)), "selfdreamer_version": _version()}
    if not os.path.exists(path):
        return {**out, "run_config": None}
    cfg = load_config(file=path)
    flat = flatten(config_to_dict(cfg))
    essentials = {k: flat[k] for k in ESSENTIALS if k in flat}
    return {**out, "task": cfg.env.task, "algorithm_name": cfg.agent.algo, "run_config": essentials,
            "description": (f"SelfDreamer episodes of {cfg.env.task}, frame-masked ({getattr(cfg.env, 'mask', 'period')} "
                            f"rule, P={cfg.env.mask_period}), collected by the {cfg.agent.algo} policy of run "
                            f"{cfg.transport.run_id} ({cfg.preset} preset)")}


def _version() -> str:
    try:
        return importlib_metadata.version("selfdreamer")
    except importlib_metadata.PackageNotFoundError:
        return "unknown"


def export_minari(args) -> int:
    lock = None
    try:
        store = store_root(args.logdir)
        lock = RunLock(os.path.dirname(store), PROG)     # not while the run's program writes (and repairs) the store
        meta = run_metadata(store)
        target = check_target(datasets_root(args.out), args.dataset_id, args.force)
        episodes = StoredEpisodes.open(os.path.dirname(store))
    except (NoStore, BadTarget, ConfigError, OSError, ImportError) as exc:   # ImportError: no Minari
        if lock is not None:
            lock.release()
        return cli.fail(PROG, exc)
    try:
        summary = write(episodes, target, args.mode, meta)
    except NoEpisodes as exc:
        return cli.fail(PROG, f"{store}: {exc} (skipped: {_skipped(episodes.skipped)})", code=1)
    except BadTarget as exc:
        return cli.fail(PROG, exc)
    except OSError as exc:
        return cli.fail(PROG, f"{target.path}: {exc}", code=1)
    finally:
        lock.release()
    print(f"{PROG}: wrote {args.dataset_id} to {target.path}: {summary.episodes} episodes, {summary.steps} steps "
          f"of {', '.join(summary.tasks)} at P={', '.join(map(str, summary.periods))}, {args.mode} observations, "
          f"in {summary.seconds:.1f}s; skipped {_skipped(episodes.skipped)}", flush=True)
    return 0


def _skipped(skipped: dict) -> str:
    return ", ".join(f"{n} {why.replace('_', ' ')}" for why, n in skipped.items()) + " episode(s)"


def main(argv=None) -> int:
    args = parse_args(argv)
    cli.setup_logging(args.log_level)
    if args.format == "minari":
        return export_minari(args)
    raise AssertionError(args.format)


if __name__ == "__main__":
    raise SystemExit(main())

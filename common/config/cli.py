"""The command-line vocabulary every program shares, and how its flags become a Config.

    p = parser("selfdreamer-edge", "one edge device")
    add_config_args(p)                       # --preset --config --set --run-id --log-level
    args = p.parse_args(argv)
    cfg = config_from_args(args, flag_values(args, EDGE_FLAGS))  # typed values; None = not given

Every program's flags (and the edge's Python API, whose keywords are the same names) become config
keys through one table per program below and one helper, `flag_values`.

Errors are one line, `program: what is wrong`, exit status 2 (argparse's usage block is left out:
`--help` shows it). `--help` shows the defaults and the choices.
"""
from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Mapping

from .agent import ALGOS
from .load import load_config
from .presets import DEFAULT_PRESET, PRESETS

LOG_LEVELS = ("DEBUG", "INFO", "WARNING", "ERROR")

# flag (argparse dest, or the Python API's keyword) -> config key
CONFIG_FLAGS = {"run_id": "transport.run_id", "algo": "agent.algo", "device": "train.device"}  # add_config_args
ENV_FLAGS = {"task": "env.task", "mask_period": "env.mask_period", "seed": "train.seed"}
EDGE_FLAGS = {**ENV_FLAGS, "server": "edge.server", "edge_id": "edge.edge_id", "episodes": "edge.episodes",
              "outbox": "edge.outbox", "deadline": "edge.deadline_s", "secure": "transport.secure",
              "run_id": "transport.run_id"}                       # selfdreamer-edge and edge/api.py's Edge
CLOUD_FLAGS = {"workers": "cloud.workers", "listen": "cloud.listen", "connect": "cloud.connect",
               "task": "env.task", "logdir": "cloud.logdir", "deadline": "cloud.deadline_s",
               "secure": "transport.secure", "learners": "cloud.learners"}   # selfdreamer-cloud
TRAIN_FLAGS = {**ENV_FLAGS, "steps": "train.steps", **CONFIG_FLAGS}         # selfdreamer-train


class Parser(argparse.ArgumentParser):
    def error(self, message: str):
        self.exit(2, f"{self.prog}: {message}\n")


def parser(prog: str, description: str) -> Parser:
    return Parser(prog=prog, description=description, formatter_class=argparse.RawDescriptionHelpFormatter)


def _level(text: str) -> str:
    level = text.upper()
    if level not in LOG_LEVELS:
        raise argparse.ArgumentTypeError(f"{text!r} is not a log level (allowed: {', '.join(LOG_LEVELS)})")
    return level


def add_log_level(p: argparse.ArgumentParser) -> None:
    p.add_argument("--log-level", type=_level, default="INFO", metavar="LEVEL",
                   help=f"{' | '.join(LOG_LEVELS)} (default: INFO)")


def add_run_id(p: argparse.ArgumentParser) -> None:
    p.add_argument("--run-id", help="run id (transport.run_id; default: default); edges and cloud must match")


def add_config_args(p: argparse.ArgumentParser, *, algo: bool = False, device: bool = False) -> None:
    p.add_argument("--preset", choices=list(PRESETS), default=None,
                   help=f"config preset (default: {DEFAULT_PRESET}, or the --config file's); "
                        "edges and cloud must use the same")
    p.add_argument("--config", metavar="FILE", help="YAML config file merged over the preset")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="any config value, e.g. --set train.batch=8 (repeatable; see common/config/)")
    if algo:
        p.add_argument("--algo", choices=list(ALGOS), help="the learning algorithm (agent.algo; default: selfdreamer)")
    if device:
        p.add_argument("--device", metavar="DEVICE", help="cpu, cuda or cuda:N (train.device; default: cpu)")
    add_run_id(p)
    add_log_level(p)


def flag_values(given, table: Mapping[str, str], **replace) -> dict:
    """config key -> value of every flag of `table` that was given: `given` is an argparse
    Namespace or a dict of keyword arguments; a value in `replace` (a converted one, e.g. a tuple
    for a list) stands in for the flag's own; None means not given and is left out."""
    def value(flag):
        if flag in replace:
            return replace[flag]
        return given.get(flag) if isinstance(given, Mapping) else getattr(given, flag, None)
    return {key: value(flag) for flag, key in table.items() if value(flag) is not None}


def config_from_args(args, values: dict | None = None):
    """The Config of --preset/--config, the typed `values` of the program's flags (None = not
    given), then --set; run id, algo and device flags included when the parser has them."""
    given = {k: v for k, v in {**flag_values(args, CONFIG_FLAGS), **(values or {})}.items() if v is not None}
    return load_config(args.preset, file=args.config or None, overrides=args.set, values=given)


def setup_logging(level: str, name: str = "%(name)s") -> None:
    logging.basicConfig(level=level, stream=sys.stderr, format=f"%(asctime)s %(levelname)s {name}: %(message)s")


def fail(prog: str, exc: BaseException, code: int = 2) -> int:
    print(f"{prog}: {exc}", file=sys.stderr, flush=True)
    return code

"""The command-line vocabulary every program shares, and how its flags become a Config.

    p = parser("selfdreamer-edge", "one edge device")
    add_config_args(p)                       # --preset --config --set --run-id --log-level
    args = p.parse_args(argv)
    cfg = config_from_args(args, {"env.task": args.task, ...})   # typed values; None = not given

Errors are one line, `program: what is wrong`, exit status 2 (argparse's usage block is left out:
`--help` shows it). `--help` shows the defaults and the choices.
"""
from __future__ import annotations

import argparse
import logging
import sys

from .agent import ALGOS
from .load import load_config
from .presets import DEFAULT_PRESET, PRESETS

LOG_LEVELS = ("DEBUG", "INFO", "WARNING", "ERROR")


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


def config_from_args(args, values: dict | None = None):
    """The Config of --preset/--config, the typed `values` of the program's flags (None = not
    given), then --set; run id, algo and device flags included when the parser has them."""
    flags = dict(values or {})
    for flag, key in (("run_id", "transport.run_id"), ("algo", "agent.algo"), ("device", "train.device")):
        if getattr(args, flag, None) is not None:
            flags.setdefault(key, getattr(args, flag))
    given = {k: v for k, v in flags.items() if v is not None}
    return load_config(args.preset, file=args.config or None, overrides=args.set, values=given)


def setup_logging(level: str, name: str = "%(name)s") -> None:
    logging.basicConfig(level=level, stream=sys.stderr, format=f"%(asctime)s %(levelname)s {name}: %(message)s")


def fail(prog: str, exc: BaseException, code: int = 2) -> int:
    print(f"{prog}: {exc}", file=sys.stderr, flush=True)
    return code

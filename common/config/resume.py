"""Starting or resuming a run folder without hurting it.

    cfg, resumed = open_run(logdir, fresh_cfg, command, program="selfdreamer-cloud")

A new folder gets `config.yaml` (the run's truth from then on) and `config-history.yaml` (one entry
per start: time, program, code version, what changed). An existing one is resumed with its saved
config; the command line may change only what does not alter what is learnt (RESUMABLE: the
budget, the device, workers, logging, networking). Anything else that differs (architecture, task,
algorithm, batch, ...) is refused with the list of keys, before anything is written. `new_run`
moves an existing folder aside (`<logdir>.prev-<time>`, nothing is deleted) and starts over.
"""
from __future__ import annotations

import dataclasses
import datetime
import json
import logging
import os
import subprocess
import tempfile
from typing import Any

import yaml

from .load import config_to_dict, load_config, read_yaml, save_config
from ..runlock import LOCK             # a folder holding only the run lock is empty
from .errors import ConfigError
from .schema import Config

log = logging.getLogger(__name__)
CONFIG, HISTORY = "config.yaml", "config-history.yaml"
# what a resumed run may change: where and how long it runs, not what it learns
RESUMABLE = ("train.steps", "train.device", "train.threads", "train.precision", "train.compile", "train.cuda_graphs",
             "train.log_every", "train.checkpoint_every", "train.eval_every", "train.eval_eps",
             "train.replay_capacity", "train.replay_compressed", "cloud.*", "edge.*", "transport.*")
FIXED = ("transport.run_id",)          # the store's chunks carry it


@dataclasses.dataclass(frozen=True)
class Command:
    """What the command line asked for, to be re-applied over a saved config."""
    preset: str | None = None
    file: str | None = None
    values: dict = dataclasses.field(default_factory=dict)
    overrides: tuple[str, ...] = ()


def resumable(key: str) -> bool:
    if key in FIXED:
        return False
    return any(key == r or (r.endswith(".*") and key.startswith(r[:-1])) for r in RESUMABLE)


def flatten(tree: dict, prefix: str = "") -> dict[str, Any]:
    out = {}
    for k, v in tree.items():
        if isinstance(v, dict):
            out.update(flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def diff(a: Config, b: Config) -> dict[str, tuple[Any, Any]]:
    fa, fb = flatten(config_to_dict(a)), flatten(config_to_dict(b))
    return {k: (fa.get(k), fb.get(k)) for k in sorted(set(fa) | set(fb)) if fa.get(k) != fb.get(k)}


def open_run(logdir: str, fresh: Config, command: Command, *, program: str,
             new_run: bool = False) -> tuple[Config, bool]:
    """The run's config (saved for a new run; saved + allowed changes on resume) and whether it resumes."""
    path = os.path.join(logdir, CONFIG)
    if new_run and os.path.isdir(logdir) and set(os.listdir(logdir)) - {LOCK}:
        moved = f"{logdir.rstrip(os.sep)}.prev-{datetime.datetime.now():%Y%m%d-%H%M%S}"
        os.rename(logdir, moved)
        print(f"{program}: --new-run: moved the previous run to {moved}", flush=True)
    if not os.path.exists(path):
        _save(fresh, logdir, path)
        _record(logdir, program, "new run", {})
        return fresh, False
    saved = load_config(file=path)
    if command.preset is not None and command.preset != saved.preset:
        changed = diff(saved, fresh)
        raise ConfigError(_refusal(logdir, {k: v for k, v in changed.items() if not resumable(k)}
                                   or {"preset": (saved.preset, command.preset)}))
    values = dict(command.values)
    if command.file:                  # a --config file on resume: its keys, over the saved config
        tree = read_yaml(command.file)
        tree.pop("preset", None)
        values.update(flatten(tree))
    resumed = load_config(file=path, overrides=command.overrides, values=values)
    changed = diff(saved, resumed)
    refused = {k: v for k, v in changed.items() if not resumable(k)}
    if refused:
        raise ConfigError(_refusal(logdir, refused))
    if changed:
        _save(resumed, logdir, path)
    _record(logdir, program, "resume", changed)
    return resumed, True


FIRST = ("preset", "env.task", "agent.algo", "model.", "env.")      # the differences a user looks for


def _refusal(logdir: str, refused: dict) -> str:
    rank = lambda k: next((i for i, p in enumerate(FIRST) if k.startswith(p)), len(FIRST))  # noqa: E731
    order = sorted(refused, key=lambda k: (rank(k), k))
    shown = "; ".join(f"{k} {refused[k][0]!r} -> {refused[k][1]!r}" for k in order[:8])
    more = f" and {len(refused) - 8} more" if len(refused) > 8 else ""
    return (f"--logdir {logdir}: resuming this run would change what it learns: {shown}{more} "
            f"(allowed on resume: {', '.join(RESUMABLE)}); start over with --new-run or another --logdir")


def code_version() -> str:
    """The package version, plus `git describe` when it runs from a git checkout."""
    from importlib import metadata
    try:
        version = metadata.version("selfdreamer")
    except metadata.PackageNotFoundError:
        version = "unknown"
    here = os.path.dirname(os.path.abspath(__file__))
    try:
        done = subprocess.run(["git", "-C", here, "describe", "--always", "--dirty", "--tags"],
                              capture_output=True, text=True, timeout=5)
        if done.returncode == 0 and done.stdout.strip():
            version += f" ({done.stdout.strip()})"
    except (OSError, subprocess.SubprocessError):
        pass
    return version


def _save(cfg: Config, logdir: str, path: str) -> None:
    """The run's config is its truth: a run that cannot write it does not start (one line)."""
    try:
        os.makedirs(logdir, exist_ok=True)
        save_config(cfg, path)
    except OSError as exc:
        raise ConfigError(f"--logdir {logdir}: cannot write the run's config {path}: "
                          f"{exc.strerror or exc}") from None


def _record(logdir: str, program: str, event: str, changed: dict) -> None:
    """One entry in config-history.yaml. It is a record, not the run's state: a full disk skips it
    with a warning naming the file, and the run goes on."""
    path = os.path.join(logdir, HISTORY)
    history = []
    if os.path.exists(path):
        with open(path) as fh:
            history = yaml.safe_load(fh) or []
    history.append({"time": datetime.datetime.now().astimezone().isoformat(timespec="seconds"),
                    "program": program, "event": event, "code_version": code_version(),
                    "changes": {k: [a, b] for k, (a, b) in json.loads(json.dumps(changed)).items()}})
    tmp = None
    try:
        fd, tmp = tempfile.mkstemp(dir=logdir, suffix=".tmp")
        with os.fdopen(fd, "w") as fh:
            yaml.safe_dump(history, fh, sort_keys=False)
        os.replace(tmp, path)
    except OSError as exc:
        if tmp and os.path.exists(tmp):
            os.unlink(tmp)
        log.warning("%s not updated (%s); the run goes on", path, exc.strerror or exc)

"""Building a frozen Config from a preset, a YAML file and `key=value` overrides, with type checks."""
from __future__ import annotations

import dataclasses
import json
import os
import tempfile
import typing
from typing import Any, Iterable

import yaml

from .agent import AgentConfig
from .errors import ConfigError
from .presets import ALGO_PRESETS, DEFAULT_PRESET, PRESETS
from .schema import Config
from .validate import validate


def _coerce(value: Any, typ: Any, key: str) -> Any:
    origin = typing.get_origin(typ)
    if hasattr(typ, "coerce"):            # a type that reads its own values (train.py CompileMode)
        return typ.coerce(value, key)
    if dataclasses.is_dataclass(typ):
        if not isinstance(value, dict):
            raise ConfigError(f"{key}: expected a mapping, got {value!r}")
        return _build(typ, value, key)
    if origin is tuple:
        if isinstance(value, str):
            value = [v for v in value.split(",") if v] if not value.startswith("[") else yaml.safe_load(value)
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{key}: expected a list, got {value!r}")
        (inner, _) = typing.get_args(typ)
        return tuple(_coerce(v, inner, f"{key}[{i}]") for i, v in enumerate(value))
    if typ is bool:
        if isinstance(value, str):
            low = value.strip().lower()
            if low in ("1", "true", "yes", "on"):
                return True
            if low in ("0", "false", "no", "off"):
                return False
        if isinstance(value, bool):
            return value
        raise ConfigError(f"{key}: expected true or false, got {value!r}")
    if typ is int:
        if isinstance(value, bool):
            raise ConfigError(f"{key}: expected an integer, got {value!r}")
        if isinstance(value, str):
            try:
                value = float(value) if any(c in value for c in ".eE") else int(value)
            except ValueError:
                raise ConfigError(f"{key}: expected an integer, got {value!r}") from None
        if isinstance(value, float):
            if not value.is_integer():
                raise ConfigError(f"{key}: expected an integer, got {value!r}")
            value = int(value)
        if not isinstance(value, int):
            raise ConfigError(f"{key}: expected an integer, got {value!r}")
        return value
    if typ is float:
        if isinstance(value, bool):
            raise ConfigError(f"{key}: expected a number, got {value!r}")
        try:
            return float(value)
        except (TypeError, ValueError):
            raise ConfigError(f"{key}: expected a number, got {value!r}") from None
    if typ is str:
        if not isinstance(value, (str, int, float)) or isinstance(value, bool):
            raise ConfigError(f"{key}: expected a string, got {value!r}")
        return str(value)
    raise ConfigError(f"{key}: unsupported type {typ!r}")


def _build(cls: type, values: dict, prefix: str = "") -> Any:
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(values) - names)
    if unknown:
        where = f"{prefix}." if prefix else ""
        raise ConfigError(f"unknown config key {where}{unknown[0]} (known: {', '.join(sorted(names))})")
    kwargs = {}
    for f in dataclasses.fields(cls):
        if f.name in values:
            key = f"{prefix}.{f.name}" if prefix else f.name
            kwargs[f.name] = _coerce(values[f.name], hints[f.name], key)
    return cls(**kwargs)


def config_to_dict(cfg: Any) -> dict:
    def conv(v):
        if dataclasses.is_dataclass(v):
            return {f.name: conv(getattr(v, f.name)) for f in dataclasses.fields(v)}
        if isinstance(v, tuple):
            return [conv(x) for x in v]
        return v
    return conv(cfg)


def _merge(base: dict, update: dict) -> dict:
    out = dict(base)
    for k, v in update.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = _merge(out[k], v)
        else:
            out[k] = v
    return out


def _set_path(tree: dict, path: str, value: Any) -> dict:
    parts = path.split(".")
    if not all(parts):
        raise ConfigError(f"bad config key {path!r}")
    update: dict = {}
    node = update
    for p in parts[:-1]:
        node = node.setdefault(p, {})
    node[parts[-1]] = value
    return _merge(tree, update)


def config_from_dict(values: dict) -> Config:
    return _build(Config, values)


def load_config(preset: str | None = None, file: str | os.PathLike | None = None,
                overrides: Iterable[str] = (), values: dict | None = None) -> Config:
    """Preset, its layer for the run's agent.algo (presets.py ALGO_PRESETS), then the YAML file,
    then typed `values` ({"env.task": "walker_run", ...} or nested), then `section.key=value`
    strings; validated (validate.py) and frozen.

    A file may name its preset (`preset: small`); naming another with `preset=` is refused rather
    than letting one silently win. Neither: DEFAULT_PRESET."""
    tree: dict = {}
    if file:
        tree = read_yaml(file)
        saved = tree.get("preset")
        if preset is not None and saved is not None and saved != preset:
            raise ConfigError(f"preset: {os.fspath(file)} says {saved!r} and the command line says {preset!r} "
                              "(allowed: one of them, or the same in both)")
        preset = saved if saved is not None else preset
    preset = DEFAULT_PRESET if preset is None else preset
    if preset not in PRESETS:
        raise ConfigError(f"preset: unknown preset {preset!r} (allowed: {', '.join(PRESETS)})")
    tree = _merge(tree, {"preset": preset})                # what the user gave, over the preset below
    for key, value in (values or {}).items():
        tree = _set_path(tree, key, value) if "." in key else _merge(tree, {key: value})
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"--set {item!r}: expected section.key=value")
        key, raw = item.split("=", 1)
        tree = _set_path(tree, key.strip(), raw)
    tree = _merge(preset_tree(preset, _algo_of(_merge(PRESETS[preset], tree))), tree)
    tree = _derived_defaults(tree)
    cfg = config_from_dict(tree)
    validate(cfg)
    return cfg


def preset_tree(preset: str, algo: str) -> dict:
    """The preset's tree with its layer for `algo` over it (presets.py ALGO_PRESETS): e.g. the
    paper preset's batch is 150 x 50 for tpc and 50 x 51 for selfdreamer."""
    return _merge(PRESETS[preset], ALGO_PRESETS.get(preset, {}).get(algo, {}))


def _algo_of(tree: dict) -> str:
    agent = tree.get("agent")
    algo = agent.get("algo", AgentConfig.algo) if isinstance(agent, dict) else AgentConfig.algo
    return algo if isinstance(algo, str) else AgentConfig.algo     # a wrong type is refused later


def read_yaml(file) -> dict:
    path = os.fspath(file)
    try:
        with open(path) as fh:
            loaded = yaml.safe_load(fh) or {}
    except FileNotFoundError:
        raise ConfigError(f"config: no such file {path!r}") from None
    except OSError as exc:
        raise ConfigError(f"config: cannot read {path!r}: {exc.strerror}") from None
    except yaml.YAMLError as exc:
        where = getattr(exc, "problem_mark", None)
        at = f" at line {where.line + 1}, column {where.column + 1}" if where is not None else ""
        problem = getattr(exc, "problem", None) or str(exc).splitlines()[0]
        raise ConfigError(f"config: {path!r} is not valid YAML{at}: {problem}") from None
    if not isinstance(loaded, dict):
        raise ConfigError(f"config: {path!r}: expected a mapping of sections at the top level, "
                          f"got {type(loaded).__name__}")
    return loaded


def _derived_defaults(tree: dict) -> dict:
    """Values that follow from others unless given explicitly: TPC's posterior sees only the
    image embedding (reference section 7), so `agent.algo=tpc` alone selects `rssm.posterior=embed`;
    the encoder reads the env's frames, so `env.image_size` alone sets `model.encoder.image_size`."""
    model = tree.get("model", {})
    if tree.get("agent", {}).get("algo") == "tpc" and "posterior" not in model.get("rssm", {}):
        tree = _set_path(tree, "model.rssm.posterior", "embed")
    if "image_size" in tree.get("env", {}) and "image_size" not in model.get("encoder", {}):
        tree = _set_path(tree, "model.encoder.image_size", tree["env"]["image_size"])
    return tree


def replace_path(cfg: Config, path: str, value: Any) -> Config:
    """A new Config with one value changed, validated like every other."""
    new = config_from_dict(_set_path(config_to_dict(cfg), path, value))
    validate(new)
    return new


def save_config(cfg: Config, path: str | os.PathLike) -> None:
    """Atomically write the config as YAML (and it loads back to an equal Config)."""
    path = os.fspath(path)
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=os.path.dirname(path) or ".", suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as fh:
            yaml.safe_dump(json.loads(json.dumps(config_to_dict(cfg))), fh, sort_keys=False)
        os.replace(tmp, path)
    except BaseException:                 # a full disk: leave no partial file behind
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise

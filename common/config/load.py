"""Building a frozen Config from a preset, a YAML file and `key=value` overrides, with type checks."""
from __future__ import annotations

import dataclasses
import json
import os
import tempfile
import typing
from typing import Any, Iterable

import yaml

from selfdreamer.protocol.messages import WEIGHT_DTYPES

from .presets import PRESETS
from .schema import Config, ConfigError


def _coerce(value: Any, typ: Any, key: str) -> Any:
    origin = typing.get_origin(typ)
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


def load_config(preset: str = "paper", file: str | os.PathLike | None = None,
                overrides: Iterable[str] = (), values: dict | None = None) -> Config:
    """Preset, then the YAML file (which may name its own preset), then `section.key=value` strings."""
    tree: dict = {}
    if file:
        with open(file) as fh:
            loaded = yaml.safe_load(fh) or {}
        if not isinstance(loaded, dict):
            raise ConfigError(f"{file}: expected a mapping at the top level")
        preset = loaded.get("preset", preset)
        tree = loaded
    if preset not in PRESETS:
        raise ConfigError(f"preset: unknown preset {preset!r} (known: {', '.join(PRESETS)})")
    tree = _merge(_merge(PRESETS[preset], tree), {"preset": preset})
    tree = _merge(tree, values or {})
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"override {item!r}: expected section.key=value")
        key, raw = item.split("=", 1)
        tree = _set_path(tree, key.strip(), raw)
    tree = _derived_defaults(tree)
    cfg = config_from_dict(tree)
    validate(cfg)
    return cfg


def _derived_defaults(tree: dict) -> dict:
    """Values that follow from others unless given explicitly: TPC's posterior sees only the
    image embedding (reference section 7), so `agent.algo=tpc` alone selects `rssm.posterior=embed`."""
    if tree.get("agent", {}).get("algo") == "tpc" and "posterior" not in tree.get("model", {}).get("rssm", {}):
        tree = _set_path(tree, "model.rssm.posterior", "embed")
    return tree


def replace_path(cfg: Config, path: str, value: Any) -> Config:
    return config_from_dict(_set_path(config_to_dict(cfg), path, value))


def validate(cfg: Config) -> None:
    from .agent import ALGOS
    if cfg.agent.algo not in ALGOS:
        raise ConfigError(f"agent.algo: unknown algorithm {cfg.agent.algo!r} (known: {', '.join(ALGOS)})")
    if cfg.env.mask_period < 1:
        raise ConfigError(f"env.mask_period: must be >= 1, got {cfg.env.mask_period}")
    if cfg.env.mask_phase != 0:
        # Algorithm 1 keeps step 1 (the reset frame), which every chunk's padding starts from; the
        # wire format carries the phase so that other producers can declare theirs.
        raise ConfigError(f"env.mask_phase: only 0 (Algorithm 1: the reset frame is kept) is supported, "
                          f"got {cfg.env.mask_phase}")
    if cfg.env.render not in ("faithful", "fast"):
        raise ConfigError(f"env.render: expected 'faithful' or 'fast', got {cfg.env.render!r}")
    if cfg.train.precision not in ("32", "bf16"):
        raise ConfigError(f"train.precision: expected '32' or 'bf16', got {cfg.train.precision!r}")
    c = cfg.cloud
    for name, least in (("edge_max_in_flight", 0), ("edge_bytes_per_s", 0), ("edge_burst_bytes", 0),
                        ("edge_table_size", 1)):
        if not getattr(c, name) >= least:             # NaN fails too
            raise ConfigError(f"cloud.{name}: must be >= {least}, got {getattr(c, name)}")
    tls = [n for n in ("tls_root_ca", "tls_certificate", "tls_private_key") if getattr(cfg.transport, n)]
    if cfg.transport.secure and (tls or cfg.transport.tls_mtls):
        raise ConfigError(f"transport.secure: the identity folder replaces transport.tls_*; remove "
                          f"transport.{(tls or ['tls_mtls'])[0]}")
    if cfg.cloud.weights_dtype not in WEIGHT_DTYPES:
        raise ConfigError(f"cloud.weights_dtype: expected one of {WEIGHT_DTYPES}, got {cfg.cloud.weights_dtype!r}")


def save_config(cfg: Config, path: str | os.PathLike) -> None:
    """Atomically write the config as YAML (and it loads back to an equal Config)."""
    path = os.fspath(path)
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=os.path.dirname(path) or ".", suffix=".tmp")
    with os.fdopen(fd, "w") as fh:
        yaml.safe_dump(json.loads(json.dumps(config_to_dict(cfg))), fh, sort_keys=False)
    os.replace(tmp, path)

"""The compose file, read the way `docker compose` reads it, and turned into local processes.

    project = load_project("deploy/compose.yaml", scale={"edge": 3})
    for name in project.order():                       # dependency order (depends_on)
        argv, env = project.local_process(name, replica=1)

One file serves both worlds. Docker runs each service in a container of the image built from
`deploy/Dockerfile`; `selfdreamer-launch` runs the same commands as local processes. The local
translation is small and explicit:
- variables: compose's `${VAR}`, `${VAR:-default}`, `${VAR-default}`, `${VAR:?error}`, `$VAR`, `$$`,
  from the environment, over the defaults in the file's `x-selfdreamer.local-env` (which point the
  services at 127.0.0.1 instead of the container names); each replica also gets SD_SERVICE,
  SD_REPLICA (1-based) and SD_INSTANCE (`edge-2`), which Docker leaves empty;
- the image's entrypoint is the installed console scripts: `python` is this interpreter, other
  commands come from this interpreter's bin folder first, then PATH;
- volumes: an argument or environment value under a volume's container path is rewritten to the
  host path (`/logdir/cloud` -> `<host logdir>/cloud`); relative host paths are relative to the
  compose file's folder, as in Docker. A named volume (declared under the top-level `volumes:`) is
  the folder `<logdir>/volumes/<name>`, the logdir being SD_LOGDIR (the launcher's --logdir,
  default runs/local), so that it outlives a run as Docker's outlives `docker compose down`.
Keys that only mean something to Docker (image, build, ports, shm_size, init, ...) are accepted and
kept for display. Compose keys that would make a service run or see something else than under
Docker (env_file, profiles, networks, extends, secrets, ...) are refused with the list of what is
implemented, and so is a key nobody knows, so a typo such as `depend_on` does not pass silently.

Hand-written here: the interpolation (no maintained Python package implements the compose
spec's rules; it is one regex) and the checks. YAML is PyYAML (merge keys `<<:` included), the
dependency order is the standard library's graphlib.
"""
from __future__ import annotations

import dataclasses
import graphlib
import os
import re
import shlex
import shutil
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import yaml


class ComposeError(ValueError):
    """The compose file is wrong; the message names the file, the service and the key."""


# Service keys acted on locally, and keys that only Docker uses (accepted, ignored by the launcher:
# they shape the container, not what its command does).
LOCAL_KEYS = {"command", "entrypoint", "environment", "depends_on", "deploy", "scale", "restart",
              "healthcheck", "volumes", "stop_signal", "stop_grace_period", "working_dir"}
DOCKER_KEYS = {"image", "build", "ports", "expose", "labels", "container_name", "hostname",
               "init", "ipc", "shm_size", "logging", "ulimits", "gpus", "runtime", "user", "tty",
               "stdin_open", "platform", "pull_policy", "tmpfs", "cap_add", "cap_drop", "devices",
               "extra_hosts", "security_opt", "sysctls", "privileged", "cpus", "mem_limit",
               "mem_reservation", "pids_limit", "read_only"}
# Compose keys the launcher does not implement and would change what a service runs or sees
# (its environment, which services run, its network, its files): refused, not ignored.
REFUSED_KEYS = {"env_file", "label_file", "profiles", "secrets", "configs", "network_mode", "networks",
                "extends", "links", "external_links", "volumes_from", "dns", "dns_search", "dns_opt",
                "domainname", "pid", "uts", "userns_mode", "cgroup", "cgroup_parent", "group_add",
                "post_start", "pre_stop", "develop", "attach", "provider", "models", "use_api_socket"}
TOP_KEYS = {"name", "services", "volumes", "networks", "version"}
REFUSED_TOP_KEYS = {"configs", "secrets", "include", "models"}
VOLUME_KEYS = {"name", "labels", "driver"}      # of a top-level named volume (driver: local only)
VOLUME_NAME = re.compile(r"[a-zA-Z0-9][a-zA-Z0-9_.-]*")
CONDITIONS = ("service_started", "service_healthy", "service_completed_successfully")
RESTART_MODES = ("no", "always", "on-failure", "unless-stopped")
REPLICA_VARS = ("SD_SERVICE", "SD_REPLICA", "SD_INSTANCE")
EXTENSION = "x-selfdreamer"


@dataclass(frozen=True)
class Healthcheck:
    test: tuple[str, ...]              # argv; CMD-SHELL becomes ("/bin/sh", "-c", text)
    interval_s: float = 30.0
    timeout_s: float = 30.0
    retries: int = 3
    start_period_s: float = 0.0
    start_interval_s: float = 5.0


@dataclass(frozen=True)
class Dependency:
    service: str
    condition: str = "service_started"
    required: bool = True


@dataclass(frozen=True)
class Restart:
    mode: str = "no"                   # no | always | on-failure | unless-stopped
    max_retries: int | None = None     # on-failure:N

    def wants(self, exit_code: int, restarts: int) -> bool:
        """Should a replica that exited with `exit_code`, already restarted `restarts` times, restart?"""
        if self.max_retries is not None and restarts >= self.max_retries:
            return False
        if self.mode in ("always", "unless-stopped"):
            return True
        return self.mode == "on-failure" and exit_code != 0


@dataclass(frozen=True)
class Volume:
    source: str                        # absolute host path
    target: str                        # path inside the container
    read_only: bool = False


@dataclass(frozen=True)
class Service:
    name: str
    command: tuple[str, ...]           # interpolated without the replica variables, as Docker does
    raw_command: tuple[str, ...]       # before interpolation: re-interpolated per replica
    raw_environment: tuple[tuple[str, str], ...]
    depends_on: tuple[Dependency, ...] = ()
    replicas: int = 1
    restart: Restart = Restart()
    healthcheck: Healthcheck | None = None
    volumes: tuple[Volume, ...] = ()
    stop_signal: str = "SIGTERM"
    stop_grace_s: float = 10.0
    working_dir: str | None = None
    ports: tuple[str, ...] = ()
    image: str = ""

    def instance(self, replica: int) -> str:
        return f"{self.name}-{replica}"


@dataclass(frozen=True)
class Project:
    name: str
    path: Path
    services: dict[str, Service]
    extension: dict = field(default_factory=dict)   # x-selfdreamer, interpolated
    env: dict = field(default_factory=dict)         # the environment used for interpolation

    def order(self) -> list[str]:
        """Services in an order where every service comes after what it depends on."""
        graph = {name: {d.service for d in s.depends_on} for name, s in self.services.items()}
        return list(graphlib.TopologicalSorter(graph).static_order())

    def local_process(self, name: str, replica: int) -> tuple[list[str], dict[str, str]]:
        """argv and environment of one replica run as a local process."""
        svc = self.services[name]
        env = dict(self.env)
        env.update(replica_env(svc, replica))
        where = f"{self.path}: services.{name}"
        argv = [interpolate(a, env, f"{where}.command") for a in svc.raw_command]
        extra = {k: interpolate(v, env, f"{where}.environment.{k}") for k, v in svc.raw_environment}
        argv = [map_volumes(a, svc.volumes) for a in argv]
        extra = {k: map_volumes(v, svc.volumes) for k, v in extra.items()}
        out = dict(os.environ)
        out.update({k: v for k, v in self.env.items() if k not in os.environ})
        out.update(extra)
        out.update(replica_env(svc, replica))
        return resolve_executable(argv), out


def replica_env(svc: Service, replica: int) -> dict[str, str]:
    return {"SD_SERVICE": svc.name, "SD_REPLICA": str(replica), "SD_INSTANCE": svc.instance(replica)}


# ---------------------------------------------------------------------------------------- loading
def load_project(path: str | os.PathLike, environ: Mapping[str, str] | None = None,
                 scale: Mapping[str, int] | None = None) -> Project:
    path = Path(path).resolve()
    try:
        raw = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError) as exc:
        raise ComposeError(f"{path}: cannot read: {exc}") from None
    if not isinstance(raw, dict):
        raise ComposeError(f"{path}: expected a mapping at the top level, got {type(raw).__name__}")
    env = base_env(raw, environ if environ is not None else os.environ)
    for key in raw:
        if key in REFUSED_TOP_KEYS:
            raise ComposeError(f"{path}: top-level {key!r} is not implemented by selfdreamer-launch "
                               f"(implemented: {', '.join(sorted(TOP_KEYS))}, x-*)")
        if key not in TOP_KEYS and not str(key).startswith("x-"):
            raise ComposeError(f"{path}: unknown top-level key {key!r} (known: {', '.join(sorted(TOP_KEYS))})")
    named = parse_named_volumes(interpolate_tree(raw.get("volumes"), env, f"{path}: volumes"), path,
                                Path(env.get("SD_LOGDIR") or "runs/local").resolve() / "volumes")
    services_raw = raw.get("services")
    if not isinstance(services_raw, dict) or not services_raw:
        raise ComposeError(f"{path}: `services` must be a non-empty mapping")
    services = {}
    for name, body in services_raw.items():
        services[name] = parse_service(str(name), body, path, env, named)
    for name, n in (scale or {}).items():
        if name not in services:
            raise ComposeError(f"--scale {name}={n}: no service {name!r} (services: {', '.join(services)})")
        if n < 0:
            raise ComposeError(f"--scale {name}={n}: replicas must be >= 0")
        services[name] = dataclasses.replace(services[name], replicas=n)
    ext = interpolate_tree(raw.get(EXTENSION) or {}, env, f"{path}: {EXTENSION}")
    project = Project(str(interpolate(str(raw.get("name", path.parent.name)), env, "name")), path,
                      services, ext, env)
    check_dependencies(project)
    return project


def base_env(raw: dict, environ: Mapping[str, str]) -> dict[str, str]:
    """The environment for interpolation: the file's local defaults, overridden by the real one."""
    ext = raw.get(EXTENSION) or {}
    local = ext.get("local-env") or {} if isinstance(ext, dict) else {}
    if not isinstance(local, dict):
        raise ComposeError(f"{EXTENSION}.local-env must be a mapping, got {local!r}")
    env = {str(k): str(v) for k, v in local.items()}
    env.update({k: v for k, v in environ.items() if k not in REPLICA_VARS})
    return env


def parse_named_volumes(value: Any, path: Path, base: Path) -> dict[str, str]:
    """The top-level `volumes:`: name -> the host folder that stands for it locally."""
    if value is None:
        return {}
    if not isinstance(value, dict):
        raise ComposeError(f"{path}: volumes: expected a mapping of named volumes, got {value!r}")
    out = {}
    for name, spec in value.items():
        name, spec = str(name), spec or {}
        if not VOLUME_NAME.fullmatch(name) or not isinstance(spec, dict):
            raise ComposeError(f"{path}: volumes.{name}: expected a volume name and a mapping, got {spec!r}")
        for key, v in spec.items():
            if (key not in VOLUME_KEYS and not str(key).startswith("x-")) or (key == "driver" and v != "local"):
                raise ComposeError(f"{path}: volumes.{name}: {key}: {v!r} is not implemented by selfdreamer-launch "
                                   f"(a named volume is the folder {base / name} locally; implemented: "
                                   "name, labels, driver: local)")
        out[name] = str(base / name)
    return out


def _implemented() -> str:
    return (f"implemented: {', '.join(sorted(LOCAL_KEYS))}; accepted for Docker only: "
            f"{', '.join(sorted(DOCKER_KEYS))}")


def parse_service(name: str, body: Any, path: Path, env: dict, named: Mapping[str, str] | None = None) -> Service:
    where = f"{path}: services.{name}"
    if not isinstance(body, dict):
        raise ComposeError(f"{where}: expected a mapping, got {body!r}")
    for key in body:
        if key in REFUSED_KEYS:
            raise ComposeError(f"{where}: {key!r} is not implemented by selfdreamer-launch ({_implemented()})")
        if key not in LOCAL_KEYS | DOCKER_KEYS and not str(key).startswith("x-"):
            raise ComposeError(f"{where}: unknown key {key!r} ({_implemented()})")
    if "command" not in body:
        raise ComposeError(f"{where}: needs a `command` (the launcher runs it as a local process)")
    raw_command = as_argv(body["command"], f"{where}.command")
    if body.get("entrypoint") is not None:
        raw_command = as_argv(body["entrypoint"], f"{where}.entrypoint") + raw_command
    raw_env = parse_environment(body.get("environment"), f"{where}.environment")
    command = tuple(interpolate(a, env, f"{where}.command") for a in raw_command)   # as Docker sees it
    for k, v in raw_env:
        interpolate(v, env, f"{where}.environment.{k}")     # fail early on a bad expression
    body = interpolate_tree({k: v for k, v in body.items() if k not in ("command", "entrypoint",
                                                                          "environment")}, env, where)
    return Service(
        name=name, command=command, raw_command=raw_command, raw_environment=raw_env,
        depends_on=parse_depends(body.get("depends_on"), f"{where}.depends_on"),
        replicas=parse_replicas(body, where),
        restart=parse_restart(body, where),
        healthcheck=parse_healthcheck(body.get("healthcheck"), f"{where}.healthcheck"),
        volumes=tuple(parse_volume(v, path, f"{where}.volumes", named or {}) for v in body.get("volumes") or ()),
        stop_signal=parse_signal(body.get("stop_signal", "SIGTERM"), f"{where}.stop_signal"),
        stop_grace_s=parse_duration(body.get("stop_grace_period", "10s"), f"{where}.stop_grace_period"),
        working_dir=body.get("working_dir"),
        ports=tuple(str(p) for p in body.get("ports") or ()),
        image=str(body.get("image", "")),
    )


def as_argv(value: Any, where: str) -> tuple[str, ...]:
    if isinstance(value, str):
        return tuple(shlex.split(value))
    if isinstance(value, list) and all(isinstance(v, (str, int, float)) for v in value) and value:
        return tuple(str(v) for v in value)
    raise ComposeError(f"{where}: expected a string or a non-empty list of strings, got {value!r}")


def parse_environment(value: Any, where: str) -> tuple[tuple[str, str], ...]:
    if value is None:
        return ()
    if isinstance(value, dict):
        return tuple((str(k), "" if v is None else str(v)) for k, v in value.items())
    if isinstance(value, list):
        out = []
        for item in value:
            if not isinstance(item, str) or "=" not in item:
                raise ComposeError(f"{where}: expected KEY=VALUE, got {item!r}")
            k, v = item.split("=", 1)
            out.append((k, v))
        return tuple(out)
    raise ComposeError(f"{where}: expected a mapping or a list, got {value!r}")


def parse_depends(value: Any, where: str) -> tuple[Dependency, ...]:
    if value is None:
        return ()
    if isinstance(value, list):
        return tuple(Dependency(str(v)) for v in value)
    if not isinstance(value, dict):
        raise ComposeError(f"{where}: expected a list or a mapping, got {value!r}")
    deps = []
    for name, spec in value.items():
        spec = spec or {}
        condition = spec.get("condition", "service_started")
        if condition not in CONDITIONS:
            raise ComposeError(f"{where}.{name}.condition: {condition!r} is not one of {', '.join(CONDITIONS)}")
        deps.append(Dependency(str(name), condition, bool(spec.get("required", True))))
    return tuple(deps)


def parse_replicas(body: dict, where: str) -> int:
    deploy = body.get("deploy") or {}
    value = deploy.get("replicas", body.get("scale", 1)) if isinstance(deploy, dict) else 1
    try:
        n = int(value)
    except (TypeError, ValueError):
        raise ComposeError(f"{where}.deploy.replicas: expected an integer, got {value!r}") from None
    if n < 0:
        raise ComposeError(f"{where}.deploy.replicas: must be >= 0, got {n}")
    return n


def parse_restart(body: dict, where: str) -> Restart:
    policy = (body.get("deploy") or {}).get("restart_policy")
    if policy:       # the deploy-spec form: condition none | on-failure | any
        mode = {"none": "no", "on-failure": "on-failure", "any": "always"}.get(policy.get("condition", "any"))
        if mode is None:
            raise ComposeError(f"{where}.deploy.restart_policy.condition: {policy.get('condition')!r} "
                               "is not one of none, on-failure, any")
        retries = policy.get("max_attempts")
        return Restart(mode, None if retries is None else int(retries))
    value = body.get("restart", "no")
    text = "no" if value is False else str(value)      # YAML 1.1 (PyYAML) reads a bare `no` as false
    mode, _, count = text.partition(":")
    if mode not in RESTART_MODES:
        raise ComposeError(f"{where}.restart: {text!r} is not one of {', '.join(RESTART_MODES)}")
    if count and (mode != "on-failure" or not count.isdigit()):
        raise ComposeError(f"{where}.restart: only on-failure takes a retry count (on-failure:3), got {text!r}")
    return Restart(mode, int(count) if count else None)


def parse_healthcheck(value: Any, where: str) -> Healthcheck | None:
    if not value or value.get("disable"):
        return None
    test = value.get("test")
    if isinstance(test, str):
        argv: tuple[str, ...] = ("/bin/sh", "-c", test)
    elif isinstance(test, list) and len(test) >= 2 and test[0] in ("CMD", "CMD-SHELL"):
        argv = tuple(str(t) for t in test[1:]) if test[0] == "CMD" else ("/bin/sh", "-c", " ".join(test[1:]))
    elif test == ["NONE"]:
        return None
    else:
        raise ComposeError(f"{where}.test: expected [\"CMD\", ...], [\"CMD-SHELL\", cmd] or a string, got {test!r}")
    dur = {k: parse_duration(value[k], f"{where}.{k}") for k in
           ("interval", "timeout", "start_period", "start_interval") if k in value}
    return Healthcheck(argv, dur.get("interval", 30.0), dur.get("timeout", 30.0),
                       int(value.get("retries", 3)), dur.get("start_period", 0.0),
                       dur.get("start_interval", 5.0))


def parse_volume(value: Any, path: Path, where: str, named: Mapping[str, str] | None = None) -> Volume:
    if isinstance(value, dict):
        source, target, ro = value.get("source"), value.get("target"), bool(value.get("read_only"))
    elif isinstance(value, str) and ":" in value:
        parts = value.split(":")
        source, target, ro = parts[0], parts[1], len(parts) > 2 and "ro" in parts[2].split(",")
    else:
        raise ComposeError(f"{where}: expected HOST:CONTAINER[:ro] or a mapping, got {value!r}")
    if not source or not target or not str(target).startswith("/"):
        raise ComposeError(f"{where}: needs a host source and an absolute container target, got {value!r}")
    if not (source.startswith(("/", ".", "~"))):
        if source not in (named or {}):
            raise ComposeError(f"{where}: named volume {source!r} is not declared under the top-level `volumes:`")
        return Volume(named[source], str(target), ro)
    host = Path(os.path.expanduser(source))
    return Volume(str(host if host.is_absolute() else (path.parent / host).resolve()), str(target), ro)


_DURATION = re.compile(r"(\d+(?:\.\d+)?)(ms|us|h|m|s)")


def parse_duration(value: Any, where: str) -> float:
    """Compose durations: `1m30s`, `500ms`, `10s`, or a bare number of seconds."""
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        return float(value)
    text = str(value).strip()
    parts = _DURATION.findall(text)
    if not parts or "".join(n + u for n, u in parts) != text:
        raise ComposeError(f"{where}: {value!r} is not a duration such as 10s, 1m30s or 500ms")
    scale = {"h": 3600.0, "m": 60.0, "s": 1.0, "ms": 1e-3, "us": 1e-6}
    return sum(float(n) * scale[u] for n, u in parts)


def parse_signal(value: Any, where: str) -> str:
    import signal
    name = str(value).upper()
    name = name if name.startswith("SIG") else f"SIG{name}"
    if not isinstance(getattr(signal, name, None), signal.Signals):
        raise ComposeError(f"{where}: unknown signal {value!r}")
    return name


def check_dependencies(project: Project) -> None:
    for name, svc in project.services.items():
        for dep in svc.depends_on:
            if dep.service not in project.services:
                raise ComposeError(f"{project.path}: services.{name}.depends_on: no service {dep.service!r}")
            target = project.services[dep.service]
            if dep.condition == "service_healthy" and target.healthcheck is None:
                raise ComposeError(f"{project.path}: services.{name} waits for {dep.service} to be healthy, "
                                   f"but {dep.service} has no healthcheck")
    try:
        project.order()
    except graphlib.CycleError as exc:
        raise ComposeError(f"{project.path}: depends_on has a cycle: {' -> '.join(exc.args[1])}") from None


# ---------------------------------------------------------------------------------- interpolation
_NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")
_BRACED = re.compile(r"^(?P<name>[A-Za-z_][A-Za-z0-9_]*)(?:(?P<op>:-|-|:\?|\?|:\+|\+)(?P<arg>.*))?$", re.S)


def interpolate(text: str, env: Mapping[str, str], where: str = "") -> str:
    """Compose's variable substitution (the compose spec's `Interpolation` section), nesting included."""
    text, out, i = str(text), [], 0
    while i < len(text):
        ch = text[i]
        if ch != "$" or i + 1 == len(text):
            out.append(ch)
            i += 1
            continue
        nxt = text[i + 1]
        if nxt == "$":
            out.append("$")
            i += 2
        elif nxt == "{":
            depth, j = 1, i + 2
            while j < len(text) and depth:
                depth += {"{": 1, "}": -1}.get(text[j], 0)
                j += 1
            if depth:
                raise ComposeError(f"{where}: unclosed variable expression {text[i:]!r}")
            out.append(_braced(text[i + 2:j - 1], env, where))
            i = j
        elif m := _NAME.match(text, i + 1):
            out.append(env.get(m.group(), ""))
            i = m.end()
        else:
            out.append("$")
            i += 1
    return "".join(out)


def _braced(expr: str, env: Mapping[str, str], where: str) -> str:
    b = _BRACED.match(expr)
    if not b:
        raise ComposeError(f"{where}: bad variable expression ${{{expr}}}")
    name, op, arg = b.group("name"), b.group("op"), b.group("arg") or ""
    value, is_set = env.get(name), name in env
    if op in (":-", "-"):
        return interpolate(arg, env, where) if (not value if op == ":-" else not is_set) else value
    if op in (":?", "?"):
        if (not value) if op == ":?" else (not is_set):
            raise ComposeError(f"{where}: required variable {name} is missing: {arg or 'no message'}")
        return value
    if op in (":+", "+"):
        return interpolate(arg, env, where) if (value if op == ":+" else is_set) else ""
    return value or ""


def interpolate_tree(node: Any, env: Mapping[str, str], where: str) -> Any:
    if isinstance(node, dict):
        return {k: interpolate_tree(v, env, f"{where}.{k}") for k, v in node.items()}
    if isinstance(node, list):
        return [interpolate_tree(v, env, where) for v in node]
    if isinstance(node, str):
        return interpolate(node, env, where)
    return node


# ------------------------------------------------------------------------- local translation
def map_volumes(text: str, volumes: tuple[Volume, ...]) -> str:
    """Rewrite a container path (the whole value, or the part after `=`) to its host path."""
    prefix, sep, value = text.partition("=") if text.startswith("-") and "=" in text else ("", "", text)
    for vol in sorted(volumes, key=lambda v: -len(v.target)):
        target = vol.target.rstrip("/")
        if value == target or value.startswith(target + "/"):
            return prefix + sep + vol.source + value[len(target):]
    return text


def resolve_executable(argv: list[str]) -> list[str]:
    """The image's PATH holds the package's console scripts; locally they sit beside this python."""
    head = argv[0]
    if head in ("python", "python3"):
        return [sys.executable, *argv[1:]]
    if "/" not in head:
        local = Path(sys.executable).parent / head
        found = str(local) if local.is_file() and os.access(local, os.X_OK) else shutil.which(head)
        if found:
            return [found, *argv[1:]]
    return argv

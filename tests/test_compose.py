"""deploy/compose.yaml and deploy/Dockerfile: the schema as far as this machine allows (no Docker
engine here), the local translation the launcher makes, and the compose rules it implements."""
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from selfdreamer.deploy.compose import (ComposeError, Restart, interpolate, load_project, map_volumes,
                                        parse_duration, Volume)

ROOT = Path(__file__).resolve().parents[1]
COMPOSE = ROOT / "deploy" / "compose.yaml"
DOCKERFILE = ROOT / "deploy" / "Dockerfile"


def _compose_go_binary():
    """The Go binary that the compose-go package (a test extra) ships. Its Python wrapper script
    drops the exit status, so the binary is called directly."""
    try:
        import compose
    except ImportError:
        return None
    exe = Path(compose.__file__).parent / "docker-compose"
    return str(exe) if exe.is_file() and os.access(exe, os.X_OK) else None


def docker_compose_cmd():
    """`docker compose` (the CLI plugin) or a standalone `docker-compose` v2; both parse and
    validate a file against the compose spec's schema without an engine (`config`)."""
    if shutil.which("docker"):
        ok = subprocess.run(["docker", "compose", "version"], capture_output=True, timeout=20)
        if ok.returncode == 0:
            return ["docker", "compose"]
    exe = os.environ.get("SD_DOCKER_COMPOSE") or _compose_go_binary() or shutil.which("docker-compose")
    if exe:
        out = subprocess.run([exe, "version"], capture_output=True, text=True, timeout=20)
        if out.returncode == 0 and "v2" in out.stdout:
            return [exe]
    return None


COMPOSE_CLI = docker_compose_cmd()
needs_compose = pytest.mark.skipif(
    COMPOSE_CLI is None, reason="no `docker compose` plugin and no docker-compose v2 here "
    "(pip install compose-go ships the official binary; or set SD_DOCKER_COMPOSE)")


def write(tmp_path, text, name="compose.yaml"):
    path = tmp_path / name
    path.write_text(text)
    return path


# ----------------------------------------------------------------------------- the real file
def test_stack_has_cloud_edges_and_dashboard_from_one_image():
    raw = yaml.safe_load(COMPOSE.read_text())
    services = raw["services"]
    assert set(services) == {"cloud", "edge", "dashboard"}
    for name, svc in services.items():
        assert svc["image"] == "selfdreamer:latest", name
        assert svc["build"] == {"context": "..", "dockerfile": "deploy/Dockerfile"}, name
        assert svc["environment"]["MUJOCO_GL"] == "egl", name
        assert any(str(v).endswith(":/logdir") for v in svc["volumes"]), name
    assert (COMPOSE.parent / services["cloud"]["build"]["context"] / services["cloud"]["build"]["dockerfile"]).is_file()
    assert services["edge"]["depends_on"]["cloud"]["condition"] == "service_healthy"
    assert "healthcheck" in services["cloud"]
    assert services["dashboard"]["ports"]


def test_project_loads_with_dependency_order_and_replicas():
    p = load_project(COMPOSE, environ={})
    assert p.order().index("cloud") < p.order().index("edge")
    assert p.order().index("cloud") < p.order().index("dashboard")
    assert p.services["edge"].replicas == 2
    assert p.services["cloud"].restart == Restart("on-failure", 3)
    assert p.services["cloud"].healthcheck.start_period_s == 300
    assert p.extension["endpoint"] == "tcp/127.0.0.1:7447"
    p3 = load_project(COMPOSE, environ={"SD_EDGES": "3"})
    assert p3.services["edge"].replicas == 3
    assert load_project(COMPOSE, environ={}, scale={"edge": 5}).services["edge"].replicas == 5


def test_local_processes_run_installed_programs_on_loopback_with_host_paths(tmp_path):
    p = load_project(COMPOSE, environ={"SD_LOGDIR": str(tmp_path)})
    argv, env = p.local_process("edge", 2)
    assert Path(argv[0]).name == "selfdreamer-edge"
    assert argv[argv.index("--server") + 1] == "tcp/127.0.0.1:7447"     # not the container name `cloud`
    assert argv[argv.index("--edge-id") + 1] == "edge-2"
    assert argv[argv.index("--seed") + 1] == "2"                      # replicas differ
    assert argv[argv.index("--outbox") + 1] == f"{tmp_path}/outbox/edge-2"
    assert env["SD_INSTANCE"] == "edge-2" and env["MUJOCO_GL"] == "egl"
    argv, _ = p.local_process("cloud", 1)
    assert argv[argv.index("--listen") + 1] == "tcp/127.0.0.1:7447"     # loopback, not 0.0.0.0
    assert argv[argv.index("--logdir") + 1] == f"{tmp_path}/cloud"
    argv, _ = p.local_process("dashboard", 1)
    assert argv[:3] == [sys.executable, "-m", "selfdreamer.deploy.dashboard"]
    assert argv[argv.index("--http") + 1] == "127.0.0.1:8080"


def test_user_environment_overrides_the_local_defaults():
    p = load_project(COMPOSE, environ={"SD_BIND_HOST": "0.0.0.0", "SD_ZENOH_PORT": "7500",
                                       "SD_TASK": "reacher_easy"})
    argv, _ = p.local_process("cloud", 1)
    assert argv[argv.index("--listen") + 1] == "tcp/0.0.0.0:7500"
    argv, _ = p.local_process("edge", 1)
    assert argv[argv.index("--task") + 1] == "reacher_easy"
    assert argv[argv.index("--server") + 1] == "tcp/127.0.0.1:7500"


def test_commands_parse_with_the_programs_own_parsers(tmp_path):
    p = load_project(COMPOSE, environ={"SD_LOGDIR": str(tmp_path)})
    from selfdreamer.deploy.dashboard.server import parse_args as dashboard_args
    from selfdreamer.deploy.launch import probe_parser
    args = dashboard_args(p.local_process("dashboard", 1)[0][3:])
    assert (args.host, args.port, args.run) == ("127.0.0.1", 8080, "default")
    hc = p.services["cloud"].healthcheck.test
    assert hc[:2] == ("selfdreamer-launch", "probe")
    assert probe_parser().parse_args(list(hc[2:])).alive == ["cloud"]
    edge_cli = pytest.importorskip("selfdreamer.edge.cli", reason="the edge program is not there yet")
    argv = p.local_process("edge", 1)[0]
    cfg = edge_cli.build_config(edge_cli.parse_args(argv[1:]))     # also validates the preset and task
    assert cfg.env.mask_period == 2 and cfg.edge.edge_id == "edge-1"
    docker = load_project(COMPOSE, environ={"SD_CLOUD_HOST": "cloud"})      # no replica variables
    cfg = edge_cli.build_config(edge_cli.parse_args(list(docker.services["edge"].command[1:])))
    assert cfg.edge.edge_id == ""          # empty: the edge names itself after its container's host name
    cloud_cli = pytest.importorskip("selfdreamer.cloud.cli", reason="the cloud program is not there yet")
    argv = p.local_process("cloud", 1)[0]
    cloud_cfg = cloud_cli.build_config(cloud_cli.parse_args(argv[1:]))
    assert cloud_cfg.env.task == cfg.env.task and cloud_cfg.preset == cfg.preset == "small"
    assert cloud_cfg.transport.run_id == cfg.transport.run_id == p.extension["run"]
    assert cloud_cfg.cloud.logdir == f"{tmp_path}/cloud"


def test_dockerfile_installs_cpu_torch_egl_and_every_layer():
    text = DOCKERFILE.read_text()
    assert text.splitlines()[next(i for i, l in enumerate(text.splitlines()) if l.startswith("FROM"))] \
        == "FROM python:3.11-slim"
    assert "download.pytorch.org/whl/cpu" in text and 'torch==${TORCH_VERSION}' in text
    assert "TORCH_VERSION=2.13.0" in text
    for lib in ("libegl1", "libgl1", "libglvnd0", "libegl-mesa0"):
        assert lib in text, lib
    assert "MUJOCO_GL=egl" in text
    import ast
    tree = ast.parse((ROOT / "setup.py").read_text())
    layers = next(ast.literal_eval(n.value) for n in tree.body
                  if isinstance(n, ast.Assign) and getattr(n.targets[0], "id", "") == "LAYERS")
    assert "deploy" in layers
    for layer in layers:                  # a new layer folder must not be forgotten in the image
        assert f"COPY {layer} ./{layer}" in text, layer


# ----------------------------------------------------------------------------- docker compose itself
@needs_compose
def test_docker_compose_accepts_the_file_and_sees_the_same_stack():
    env = {**os.environ, "SD_EDGES": "3"}
    out = subprocess.run([*COMPOSE_CLI, "-f", str(COMPOSE), "config", "--format", "json"], env=env,
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    cfg = json.loads(out.stdout)
    svcs = cfg["services"]
    assert set(svcs) == {"cloud", "edge", "dashboard"}
    assert svcs["edge"]["deploy"]["replicas"] == 3
    assert svcs["edge"]["command"][svcs["edge"]["command"].index("--server") + 1] == "tcp/cloud:7447"
    assert svcs["cloud"]["healthcheck"]["test"][:3] == ["CMD", "selfdreamer-launch", "probe"]
    # With Docker's values for what x-selfdreamer.local-env sets, our interpolation must give
    # exactly Docker's commands, healthcheck, replicas, restart policies and dependencies.
    docker_env = {"SD_EDGES": "3", "SD_CLOUD_HOST": "cloud", "SD_BIND_HOST": "0.0.0.0",
                  "SD_OUTBOX": "/tmp/selfdreamer-outbox"}
    ours = load_project(COMPOSE, environ=docker_env)
    for name, svc in svcs.items():
        mine = ours.services[name]
        assert list(mine.command) == svc["command"], name
        assert svc.get("deploy", {}).get("replicas", 1) == mine.replicas, name
        assert svc.get("restart", "no") == mine.restart.mode + (
            f":{mine.restart.max_retries}" if mine.restart.max_retries is not None else ""), name
        assert {k: v["condition"] for k, v in svc.get("depends_on", {}).items()} == \
            {d.service: d.condition for d in mine.depends_on}, name
    assert svcs["cloud"]["healthcheck"]["test"][1:] == list(ours.services["cloud"].healthcheck.test)


@needs_compose
def test_docker_compose_rejects_what_our_loader_rejects(tmp_path):
    path = write(tmp_path, "services:\n  a:\n    command: [x]\n    depend_on: [b]\n")
    out = subprocess.run([*COMPOSE_CLI, "-f", str(path), "config"], capture_output=True, text=True, timeout=60)
    assert out.returncode != 0 and "depend_on" in out.stderr
    with pytest.raises(ComposeError, match="depend_on"):
        load_project(path)


# ----------------------------------------------------------------------------- rules we implement
@pytest.mark.parametrize("text, env, want", [
    ("${A}", {"A": "1"}, "1"),
    ("${A:-d}", {}, "d"),
    ("${A:-d}", {"A": ""}, "d"),
    ("${A-d}", {"A": ""}, ""),
    ("${A-d}", {}, "d"),
    ("$A/x", {"A": "p"}, "p/x"),
    ("$$A", {"A": "p"}, "$A"),
    ("${A:-${B:-z}}", {}, "z"),
    ("${A:+set}", {"A": "1"}, "set"),
    ("${A:+set}", {}, ""),
    ("tcp/${H:-cloud}:${P:-7447}", {"H": "127.0.0.1"}, "tcp/127.0.0.1:7447"),
])
def test_interpolation_follows_the_compose_spec(text, env, want):
    assert interpolate(text, env) == want


def test_required_variable_and_bad_expression_are_errors():
    with pytest.raises(ComposeError, match="required variable TOKEN is missing: set it"):
        interpolate("${TOKEN:?set it}", {})
    with pytest.raises(ComposeError, match="bad variable"):
        interpolate("${1A}", {})


@pytest.mark.parametrize("value, seconds", [("10s", 10), ("1m30s", 90), ("500ms", 0.5), (3, 3), ("1h", 3600)])
def test_durations(value, seconds):
    assert parse_duration(value, "x") == pytest.approx(seconds)


@pytest.mark.parametrize("bad", ["10", "ten", "5 s", "1d"])
def test_bad_durations_are_named(bad):
    with pytest.raises(ComposeError, match="is not a duration"):
        parse_duration(bad, "services.a.healthcheck.interval")


def test_restart_policy():
    assert Restart("no").wants(1, 0) is False
    assert Restart("on-failure").wants(1, 0) and not Restart("on-failure").wants(0, 0)
    assert Restart("on-failure", 2).wants(1, 1) and not Restart("on-failure", 2).wants(1, 2)
    assert Restart("always").wants(0, 100) and Restart("unless-stopped").wants(0, 0)


def test_volume_paths_are_mapped_only_under_the_target():
    vols = (Volume("/host/logs", "/logdir"),)
    assert map_volumes("/logdir", vols) == "/host/logs"
    assert map_volumes("/logdir/cloud", vols) == "/host/logs/cloud"
    assert map_volumes("--logdir=/logdir/x", vols) == "--logdir=/host/logs/x"
    assert map_volumes("/logdirectory", vols) == "/logdirectory"
    assert map_volumes("tcp/127.0.0.1:7447", vols) == "tcp/127.0.0.1:7447"


@pytest.mark.parametrize("body, message", [
    ("services:\n  a:\n    command: [x]\n    depend_on: [b]\n", "unknown key 'depend_on'"),
    ("services:\n  a:\n    command: [x]\n    depends_on: [b]\n", "no service 'b'"),
    ("services:\n  a:\n    command: [x]\n    depends_on: [b]\n  b:\n    command: [y]\n    depends_on: [a]\n",
     "cycle"),
    ("services:\n  a:\n    command: [x]\n  b:\n    command: [y]\n    depends_on:\n      a: {condition: service_healthy}\n",
     "a has no healthcheck"),
    ("services:\n  a:\n    command: [x]\n    restart: sometimes\n", "restart: 'sometimes'"),
    ("services:\n  a:\n    command: [x]\n    deploy: {replicas: many}\n", "replicas: expected an integer"),
    ("services:\n  a:\n    image: x\n", "needs a `command`"),
    ("services:\n  a:\n    command: [x]\n    volumes: [data:/data]\n", "named volume"),
    ("servics:\n  a: {}\n", "unknown top-level key 'servics'"),
    ("services: {}\n", "non-empty mapping"),
    ("services:\n  a:\n    command: [x]\n    depends_on:\n      b: {condition: service_ready}\n  b:\n    command: [y]\n",
     "service_ready"),
])
def test_mistakes_are_refused_with_the_key_named(tmp_path, body, message):
    with pytest.raises(ComposeError, match=message.replace("(", r"\(").replace("[", r"\[")):
        load_project(write(tmp_path, body))


def test_scale_of_an_unknown_service_is_refused(tmp_path):
    with pytest.raises(ComposeError, match="no service 'edges'"):
        load_project(COMPOSE, environ={}, scale={"edges": 2})


def test_healthcheck_forms_and_merge_keys(tmp_path):
    path = write(tmp_path, """
x-base: &base
  environment: {K: v}
services:
  a:
    <<: *base
    command: "prog --flag 'two words'"
    healthcheck: {test: ["CMD-SHELL", "exit 0"], interval: 2s}
  b:
    <<: *base
    command: [prog]
    healthcheck: {test: "true"}
    deploy: {restart_policy: {condition: on-failure, max_attempts: 4}}
""")
    p = load_project(path, environ={})
    assert p.services["a"].command == ("prog", "--flag", "two words")
    assert p.services["a"].healthcheck.test == ("/bin/sh", "-c", "exit 0")
    assert p.services["a"].healthcheck.interval_s == 2
    assert p.services["b"].healthcheck.test == ("/bin/sh", "-c", "true")
    assert p.services["b"].restart == Restart("on-failure", 4)
    assert dict(p.services["b"].raw_environment) == {"K": "v"}

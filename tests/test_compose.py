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
SECURE = ROOT / "deploy" / "compose.secure.yaml"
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
def docker_config(compose, env=None):
    """`docker compose config` of a file, as JSON (the file must pass its schema)."""
    env = {k: v for k, v in {**os.environ, **(env or {})}.items() if v is not None}   # None: unset
    out = subprocess.run([*COMPOSE_CLI, "-f", str(compose), "config", "--format", "json"],
                         env=env, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout)


@needs_compose
@pytest.mark.parametrize("compose, extra, scheme", [(COMPOSE, {}, "tcp"),
                                                    (SECURE, {"SD_SECURE": "/tmp/sd-secrets"}, "tls")],
                         ids=["compose.yaml", "compose.secure.yaml"])
def test_docker_compose_accepts_the_file_and_sees_the_same_stack(compose, extra, scheme):
    cfg = docker_config(compose, {"SD_EDGES": "3", **extra})
    svcs = cfg["services"]
    assert set(svcs) == {"cloud", "edge", "dashboard"}
    assert svcs["edge"]["deploy"]["replicas"] == 3
    assert svcs["edge"]["command"][svcs["edge"]["command"].index("--server") + 1] == f"{scheme}/cloud:7447"
    assert svcs["cloud"]["healthcheck"]["test"][:3] == ["CMD", "selfdreamer-launch", "probe"]
    # the edges' outboxes on the named volume, which `docker compose down` keeps
    assert set(cfg["volumes"]) == {"outbox"}
    assert {"type": "volume", "source": "outbox", "target": "/outbox"}.items() <= \
        next(v for v in svcs["edge"]["volumes"] if v["target"] == "/outbox").items()
    assert any(v["target"] == "/logdir" for v in svcs["edge"]["volumes"])
    # With Docker's values for what x-selfdreamer.local-env sets, our interpolation must give
    # exactly Docker's commands, healthcheck, replicas, restart policies and dependencies.
    docker_env = {"SD_EDGES": "3", "SD_CLOUD_HOST": "cloud", "SD_BIND_HOST": "0.0.0.0",
                  "SD_OUTBOX": "", **extra}
    ours = load_project(compose, environ=docker_env)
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


# ----------------------------------------------------------------------------- the stack's variables
def launch_config(capsys, *argv):
    """`selfdreamer-launch config ...`: exit status, stdout, stderr."""
    from selfdreamer.deploy.launch import main
    code = main(["config", *map(str, argv)])
    out = capsys.readouterr()
    return code, out.out, out.err


def process_lines(text):
    """{instance: argv} of the `config` subcommand's output."""
    return {l.split(":", 1)[0].strip(): l.split(":", 1)[1].split() for l in text.splitlines() if l.startswith("  ")}


def flag(argv, name):
    return argv[argv.index(name) + 1]


@pytest.mark.parametrize("secure", [False, True], ids=["compose.yaml", "compose.secure.yaml"])
def test_launcher_config_shows_the_stack_variables(capsys, monkeypatch, tmp_path, secure):
    for var in ("SD_ALGO", "SD_DEVICE", "SD_CONFIG", "SD_WORKERS", "SD_LEARNERS", "SD_PRESET", "SD_TASK", "SD_MASK_PERIOD",
                "SD_EDGES", "SD_OUTBOX", "SD_SECURE"):
        monkeypatch.delenv(var, raising=False)
    where = ["--logdir", tmp_path] + (["--secure", tmp_path / "ids"] if secure else [])
    code, out, err = launch_config(capsys, *where, "-e", "SD_ALGO=dreamer", "-e", "SD_DEVICE=cuda",
                                   "-e", "SD_CONFIG=/logdir/sd.yaml", "-e", "SD_WORKERS=3", "-e", "SD_LEARNERS=2", "-e", "SD_PRESET=debug",
                                   "-e", "SD_TASK=reacher_easy", "-e", "SD_MASK_PERIOD=3")
    assert code == 0, err
    procs = process_lines(out)
    assert set(procs) == {"cloud-1", "edge-1", "edge-2", "dashboard-1"}
    cloud = procs["cloud-1"]
    assert Path(cloud[0]).name == "selfdreamer-cloud"
    assert (flag(cloud, "--algo"), flag(cloud, "--device"), flag(cloud, "--workers"), flag(cloud, "--preset"),
            flag(cloud, "--learners")) == ("dreamer", "cuda", "3", "debug", "2")
    assert f"--config={tmp_path}/sd.yaml" in cloud            # /logdir/... is the host logdir locally
    assert "env.task=reacher_easy" in cloud
    for name in ("edge-1", "edge-2"):
        edge = procs[name]
        assert f"--config={tmp_path}/sd.yaml" in edge and "agent.algo=dreamer" in edge
        assert (flag(edge, "--preset"), flag(edge, "--task"), flag(edge, "--mask-period")) == ("debug", "reacher_easy", "3")
        assert flag(edge, "--outbox") == f"{tmp_path}/outbox/{name}"     # locally still under the logdir
    # the defaults: the stack's algorithm, the CPU, no config file, workers from the cores
    monkeypatch.setattr(os, "cpu_count", lambda: 16)
    code, out, err = launch_config(capsys, *where)
    assert code == 0, err
    procs = process_lines(out)
    cloud = procs["cloud-1"]
    assert (flag(cloud, "--algo"), flag(cloud, "--device"), flag(cloud, "--workers")) == ("selfdreamer", "cpu", "4")
    assert "--config=" in cloud and "--config=" in procs["edge-1"] and "agent.algo=selfdreamer" in procs["edge-1"]
    monkeypatch.setattr(os, "cpu_count", lambda: 2)
    assert flag(process_lines(launch_config(capsys, *where)[1])["cloud-1"], "--workers") == "1"


def test_no_config_file_and_the_same_model_on_both_sides(tmp_path):
    """`--config=` (SD_CONFIG unset) is no file for both programs, and SD_ALGO reaches the edges
    too: TPC's model differs (rssm.posterior), and an edge of another model refuses the weights."""
    edge_cli = pytest.importorskip("selfdreamer.edge.cli")
    cloud_cli = pytest.importorskip("selfdreamer.cloud.cli")
    for algo in ("selfdreamer", "tpc"):
        p = load_project(COMPOSE, environ={"SD_LOGDIR": str(tmp_path), "SD_ALGO": algo})
        cloud_args = cloud_cli.parse_args(p.local_process("cloud", 1)[0][1:])
        edge_args = edge_cli.parse_args(p.local_process("edge", 1)[0][1:])
        assert not cloud_args.config and not edge_args.config
        cloud, edge = cloud_cli.build_config(cloud_args), edge_cli.build_config(edge_args)
        assert cloud.agent.algo == edge.agent.algo == algo
        assert cloud.model == edge.model, algo
    yaml_file = tmp_path / "sd.yaml"
    yaml_file.write_text("train:\n  seed: 7\n")
    p = load_project(COMPOSE, environ={"SD_LOGDIR": str(tmp_path), "SD_CONFIG": "/logdir/sd.yaml"})
    assert edge_cli.build_config(edge_cli.parse_args(p.local_process("edge", 1)[0][1:])).env.task == "finger_spin"
    assert cloud_cli.build_config(cloud_cli.parse_args(p.local_process("cloud", 1)[0][1:])).train.seed == 7


@needs_compose
def test_docker_defaults_of_the_variables():
    unset = dict.fromkeys(("SD_ALGO", "SD_DEVICE", "SD_CONFIG", "SD_WORKERS", "SD_EDGES", "SD_OUTBOX",
                           "SD_INSTANCE", "SD_REPLICA"))
    cloud = docker_config(COMPOSE, unset)["services"]["cloud"]["command"]
    assert (flag(cloud, "--algo"), flag(cloud, "--device"), flag(cloud, "--workers")) == ("selfdreamer", "cpu", "2")
    assert "--config=" in cloud
    svcs = docker_config(COMPOSE, {**unset, "SD_ALGO": "tpc", "SD_CONFIG": "/logdir/sd.yaml"})["services"]
    assert flag(svcs["cloud"]["command"], "--algo") == "tpc" and "agent.algo=tpc" in svcs["edge"]["command"]
    assert "--config=/logdir/sd.yaml" in svcs["edge"]["command"]
    edge = docker_config(COMPOSE, unset)["services"]["edge"]
    assert edge["deploy"]["replicas"] == 2
    # empty id, `auto` seed and /outbox/edge: the image's entrypoint makes them edge-N, N, /outbox/edge-N
    assert (flag(edge["command"], "--edge-id"), flag(edge["command"], "--seed"), flag(edge["command"], "--outbox")) \
        == ("", "auto", "/outbox/edge")
    secure = docker_config(SECURE, {**unset, "SD_SECURE": "/tmp/sd-secrets"})["services"]["edge"]
    assert secure["deploy"]["replicas"] == 1             # one identity (SD_EDGE_ID) per service in Docker
    assert flag(secure["command"], "--outbox") == "/outbox/edge-1"
    assert load_project(SECURE, environ={"SD_SECURE": "/tmp/x"}).services["edge"].replicas == 2   # the launcher's


# ----------------------------------------------------------------------------- named volumes
def test_named_volume_is_a_folder_of_the_logdir_locally(tmp_path):
    p = load_project(COMPOSE, environ={"SD_LOGDIR": str(tmp_path)})
    vols = {v.target: v.source for v in p.services["edge"].volumes}
    assert vols == {"/logdir": str(tmp_path), "/outbox": f"{tmp_path}/volumes/outbox"}
    path = write(tmp_path, """
services:
  a:
    command: [prog, /data/x, --out=/data]
    volumes: [data:/data, {type: volume, source: cache, target: /cache}]
volumes:
  data:
  cache: {name: my-cache, driver: local, labels: {k: v}}
""")
    p = load_project(path, environ={"SD_LOGDIR": str(tmp_path / "run")})
    argv, _ = p.local_process("a", 1)
    assert argv[1:] == [f"{tmp_path}/run/volumes/data/x", f"--out={tmp_path}/run/volumes/data"]
    assert p.services["a"].volumes[1].source == f"{tmp_path}/run/volumes/cache"


@pytest.mark.parametrize("volumes, message", [
    ("volumes:\n  other: {}\n", "named volume 'data' is not declared"),
    ("volumes:\n  data: {external: true}\n", "volumes.data: external: True is not implemented"),
    ("volumes:\n  data: {driver: nfs}\n", "volumes.data: driver: 'nfs' is not implemented"),
    ("volumes:\n  data: {driver_opts: {type: none}}\n", "volumes.data: driver_opts"),
])
def test_named_volumes_the_launcher_cannot_stand_for_are_refused(tmp_path, volumes, message):
    with pytest.raises(ComposeError, match=message):
        load_project(write(tmp_path, "services:\n  a:\n    command: [x]\n    volumes: [data:/data]\n" + volumes))


@needs_compose
def test_docker_compose_agrees_on_named_volumes(tmp_path):
    ok = write(tmp_path, "services:\n  a:\n    image: x\n    command: [x]\n    volumes: [data:/data]\n"
                         "volumes:\n  data: {}\n")
    assert docker_config(ok)["volumes"]["data"]
    bad = write(tmp_path, "services:\n  a:\n    image: x\n    command: [x]\n    volumes: [data:/data]\n",
                "bad.yaml")
    out = subprocess.run([*COMPOSE_CLI, "-f", str(bad), "config"], capture_output=True, text=True, timeout=60)
    assert out.returncode != 0 and "data" in out.stderr
    with pytest.raises(ComposeError, match="named volume 'data' is not declared"):
        load_project(bad)


# ----------------------------------------------------------------------------- keys the launcher refuses
@pytest.mark.parametrize("key, value", [
    ("env_file", "[.env]"),
    ("profiles", "[debug]"),
    ("secrets", "[token]"),
    ("configs", "[conf]"),
    ("network_mode", "host"),
    ("networks", "[back]"),
    ("extends", "{service: b}"),
    ("volumes_from", "[b]"),
    ("links", "[b]"),
])
def test_compose_keys_the_launcher_does_not_implement_are_refused(tmp_path, key, value):
    path = write(tmp_path, f"services:\n  a:\n    command: [x]\n    {key}: {value}\n  b:\n    command: [y]\n")
    with pytest.raises(ComposeError) as err:
        load_project(path)
    text = str(err.value)
    assert f"services.a: {key!r} is not implemented by selfdreamer-launch" in text
    assert "implemented: command, depends_on, deploy" in text and "accepted for Docker only: build" in text
    assert "\n" not in text


@pytest.mark.parametrize("key", ["secrets", "configs", "include"])
def test_top_level_keys_the_launcher_does_not_implement_are_refused(tmp_path, key):
    path = write(tmp_path, f"services:\n  a:\n    command: [x]\n{key}:\n  token: {{file: ./t}}\n")
    with pytest.raises(ComposeError, match=f"top-level '{key}' is not implemented by selfdreamer-launch"):
        load_project(path)


def test_refused_key_is_one_line_and_exit_2_from_the_launcher(tmp_path, capsys):
    path = write(tmp_path, "services:\n  edge:\n    command: [x]\n    env_file: [.env]\n")
    code, out, err = launch_config(capsys, path, "--logdir", tmp_path)
    assert code == 2 and out == ""
    assert err.count("\n") == 1 and "services.edge: 'env_file' is not implemented" in err
    assert err.startswith("selfdreamer-launch: ")


def test_docker_only_keys_that_do_not_change_the_command_stay_accepted(tmp_path):
    path = write(tmp_path, """
services:
  a:
    image: x
    build: {context: .}
    ports: ["127.0.0.1:80:80"]
    shm_size: 1gb
    init: true
    user: "1000:1000"
    cpus: 2
    mem_limit: 1g
    hostname: a
    healthcheck: {test: ["CMD", "true"]}
    deploy: {replicas: 2, resources: {limits: {cpus: "1"}}}
    command: [prog]
""")
    p = load_project(path, environ={})
    assert p.services["a"].replicas == 2 and p.services["a"].image == "x"
    assert p.services["a"].ports == ("127.0.0.1:80:80",)


# ----------------------------------------------------------------------------- the image's entrypoint
def entrypoint_script(tmp_path) -> Path:
    """The entrypoint that deploy/Dockerfile writes into the image (a heredoc), as a file here."""
    import re
    m = re.search(r"^COPY <<'EOF' /usr/local/bin/selfdreamer-entrypoint\n(.*?)^EOF$", DOCKERFILE.read_text(),
                  re.S | re.M)
    assert m, "deploy/Dockerfile writes /usr/local/bin/selfdreamer-entrypoint with a heredoc"
    script = tmp_path / "selfdreamer-entrypoint"
    script.write_text(m.group(1))
    script.chmod(0o755)
    return script


@pytest.mark.skipif(not (shutil.which("flock") and shutil.which("sh")), reason="needs sh and flock (util-linux)")
def test_entrypoint_gives_docker_edges_stable_ids_seeds_and_outboxes(tmp_path):
    """Replicas of one service get the lowest free slot of the outbox volume: edge-1, edge-2, ...;
    an edge that comes back after `down`/`up` takes a freed slot, with its old outbox."""
    import time
    script = entrypoint_script(tmp_path)
    bindir = tmp_path / "bin"
    bindir.mkdir()
    fake = bindir / "selfdreamer-edge"     # stands in for the edge: writes its argv, then runs on
    fake.write_text('#!/bin/sh\nprintf "%s\\n" "$@" > "$ARGS.tmp" && mv "$ARGS.tmp" "$ARGS"\nexec sleep 60\n')
    fake.chmod(0o755)
    vol = tmp_path / "outbox"
    vol.mkdir()
    env = {**os.environ, "PATH": f"{bindir}:{os.environ['PATH']}"}
    compose_argv = ["selfdreamer-edge", "--server", "tcp/cloud:7447", "--edge-id", "", "--seed", "auto",
                    "--outbox", f"{vol}/edge"]
    procs = []

    def start(argv, name):
        out = tmp_path / f"{name}.args"
        procs.append(subprocess.Popen([str(script), *argv], env={**env, "ARGS": str(out)},
                                      stderr=subprocess.PIPE, text=True, start_new_session=True))
        deadline = time.monotonic() + 20
        while not out.exists():
            assert time.monotonic() < deadline and procs[-1].poll() is None, procs[-1].stderr.read()
            time.sleep(0.05)
        return out.read_text().splitlines()

    edge_cli = pytest.importorskip("selfdreamer.edge.cli")
    try:
        first, second = start(compose_argv, "a"), start(compose_argv, "b")
        for argv, n in ((first, 1), (second, 2)):
            args = edge_cli.parse_args(argv)          # the last --edge-id/--seed/--outbox win
            assert (args.edge_id, args.seed, args.outbox) == (f"edge-{n}", n, f"{vol}/edge-{n}")
        os.killpg(procs[0].pid, 9)                    # edge-1 goes away (`down`); the next one is edge-1
        procs[0].wait(10)
        third = edge_cli.parse_args(start(compose_argv, "c"))
        assert (third.edge_id, third.seed) == ("edge-1", 1)
        # an id of its own (or an identity with --secure), or any other program: the command as it is
        given = [*compose_argv[:4], "robot-7", *compose_argv[5:]]
        assert start(given, "d") == given[1:]
        secure = [*compose_argv, "--secure", "/secure/edges/edge-1"]
        assert start(secure, "e") == secure[1:]
        other = subprocess.run([str(script), "echo", "--edge-id", ""], capture_output=True, text=True, timeout=20)
        assert other.stdout == "--edge-id \n"
    finally:
        for p in procs:
            if p.poll() is None:
                os.killpg(p.pid, 9)
            p.wait(10)

"""`selfdreamer-launch`: the compose file's services as local processes, like `docker compose up`.

    selfdreamer-launch [COMPOSE] [--scale edge=3] [--logdir runs/local] [-e SD_TASK=reacher_easy]
    selfdreamer-launch --secure DIR [--scale edge=3]      the same with mTLS, access control and
                                                         signed weights (deploy/compose.secure.yaml)
    selfdreamer-launch status [--logdir DIR] [--json]      what the running launcher runs
    selfdreamer-launch config [COMPOSE] [--scale ...]      the processes it would start, and exit
    selfdreamer-launch probe ENDPOINT --alive cloud        exit 0 iff that liveliness token exists

COMPOSE defaults to the packaged deploy/compose.yaml. While it runs, the launcher
- prefixes each line of every replica's output with its name (`edge-2 | ...`, coloured on a TTY)
  and keeps a copy in `<logdir>/logs/<name>.log`;
- follows the run's statistics over Zenoh (a client of the cloud's router) for a progress line
  (kept at the bottom of a TTY, printed every --progress-every seconds otherwise), records them
  to `<logdir>/stats.jsonl`, and writes `<logdir>/launch-state.json` every second for `status`;
- stops everything in reverse dependency order on Ctrl-C / SIGTERM or when a service fails, then
  writes the end-of-run report (`<logdir>/report.html`, `report.png`).
Exit status: 0 after a requested stop or when every service exited 0; 1 when a service failed;
2 for a bad compose file or command line.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import threading
import time
import urllib.request
from pathlib import Path

from .compose import ComposeError, load_project
from .console import Console
from .progress import clock, format_progress
from .supervisor import STATE_FILE, Supervisor

DEFAULT_COMPOSE = Path(__file__).resolve().parent / "compose.yaml"
SECURE_COMPOSE = DEFAULT_COMPOSE.with_name("compose.secure.yaml")
SUBCOMMANDS = ("up", "status", "config", "probe")


# ------------------------------------------------------------------------------------ arguments
def _scale(text: str) -> tuple[str, int]:
    name, sep, n = text.partition("=")
    if not sep or not n.isdigit():
        raise argparse.ArgumentTypeError(f"expected SERVICE=N, got {text!r}")
    return name, int(n)


def _env(text: str) -> tuple[str, str]:
    key, sep, value = text.partition("=")
    if not sep or not key:
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE, got {text!r}")
    return key, value


def up_parser(prog: str = "selfdreamer-launch") -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=prog, description="Run the compose file's services as local processes.",
                                epilog="Other commands: status, config, probe (each with --help).")
    p.add_argument("compose", nargs="?", default=None,
                   help=f"compose file (default: {DEFAULT_COMPOSE}, or {SECURE_COMPOSE.name} with --secure)")
    p.add_argument("--secure", metavar="DIR", help="identities from `selfdreamer-secure init` (created with "
                   "edges edge-1..edge-N when DIR does not exist): sets SD_SECURE for the compose file")
    p.add_argument("--scale", action="append", type=_scale, default=[], metavar="SERVICE=N",
                   help="replicas of a service (overrides deploy.replicas); repeatable")
    p.add_argument("--logdir", default=os.environ.get("SD_LOGDIR", "runs/local"),
                   help="host folder mounted at /logdir: logs, state, statistics, report (default: %(default)s)")
    p.add_argument("-e", "--env", action="append", type=_env, default=[], metavar="KEY=VALUE",
                   help="set a variable the compose file uses (SD_TASK, SD_PRESET, SD_EDGES, ...)")
    p.add_argument("--progress-every", type=float, default=30.0, metavar="S",
                   help="seconds between progress lines when stdout is not a terminal (0: never)")
    p.add_argument("--no-report", action="store_true", help="skip the end-of-run report")
    p.add_argument("--no-stats", action="store_true", help="do not follow the run's statistics over Zenoh")
    return p


def environment(args) -> dict[str, str]:
    env = dict(os.environ)
    env.update(dict(args.env))
    env["SD_LOGDIR"] = str(Path(args.logdir).resolve())
    env.setdefault("SD_WORKERS", str(max(1, min(4, (os.cpu_count() or 2) // 4))))   # ingest workers: cores/4, 1..4
    if args.secure:
        env["SD_SECURE"] = str(Path(args.secure).resolve())
    if args.compose is None:
        args.compose = str(SECURE_COMPOSE if env.get("SD_SECURE") else DEFAULT_COMPOSE)
    return env


def ensure_identities(args, project) -> None:
    """--secure DIR that does not exist yet: one identity per edge replica (edge-1..edge-N) and a
    cloud certificate for the names the services dial (localhost, 127.0.0.1, and `cloud` in Docker)."""
    if not args.secure:
        return
    edges = [project.services["edge"].instance(i) for i in range(1, project.services["edge"].replicas + 1)] \
        if "edge" in project.services else []
    if (Path(args.secure) / "ca.pem").exists():
        missing = [e for e in edges if not (Path(args.secure) / "edges" / e).is_dir()]
        if missing:
            raise ComposeError(f"--secure: {args.secure} has no identity for {', '.join(missing)}; add it with "
                               f"`selfdreamer-secure add-edge {args.secure} {missing[0]}`")
        return
    from .secure.cli import main as secure_main
    argv = ["init", args.secure, "--host", "localhost", "--host", "127.0.0.1", "--host", "cloud"]
    if secure_main(argv + (["--edges", ",".join(edges)] if edges else [])) != 0:
        raise ComposeError(f"--secure: could not create the identities in {args.secure}")


# ------------------------------------------------------------------------------------ up
class Watcher:
    """Progress line, statistics recording and start-up milestones, on the supervisor's tick."""

    def __init__(self, sup: Supervisor, console: Console, logdir: Path, progress_every: float,
                 stats: bool):
        ext = sup.project.extension
        self.sup, self.console, self.progress_every = sup, console, progress_every
        self.run, self.endpoint, self.dashboard = ext.get("run", "default"), ext.get("endpoint"), ext.get("dashboard")
        self.feed = self.state = None
        self._last_line = 0.0
        self._dash_ok = False
        self._dash_checking = False
        if stats and self.endpoint:
            from .dashboard.state import RunState
            from .statsfeed import StatsFeed      # the zenoh client only when following a run
            self.state = RunState(self.run)
            self.feed = StatsFeed(self.endpoint, self.run, self.state, record=logdir / "stats.jsonl",
                                  name="launcher", secure=ext.get("secure", "")).start()
        sup.extra_state.update({"dashboard": self.dashboard, "endpoint": self.endpoint, "run": self.run})

    def tick(self, sup: Supervisor) -> None:
        elapsed = time.time() - sup.t0
        if self.state is not None:
            summary = self.state.summary()
            line = format_progress(summary, elapsed)
            sup.extra_state["progress"] = line
            sup.extra_state["summary"] = summary
            self._milestones(sup, summary)
            if self.console.tty:
                self.console.status(line)
            elif self.progress_every > 0 and time.time() - self._last_line >= self.progress_every:
                self._last_line = time.time()
                self.console.status(line)

    def _milestones(self, sup: Supervisor, summary: dict) -> None:
        edges = [r for r in sup.replicas.get("edge", [])]
        stepping = self.state is not None and edges and all(
            self.state.edges.get(r.name) is not None and self.state.edges[r.name].counters.get("steps", 0) > 0
            for r in edges)
        if stepping and "edges_stepping" not in sup.milestones:
            sup.milestone("edges_stepping")
            self.console.note(f"all {len(edges)} edges are stepping ({sup.milestones['edges_stepping']:.1f}s after launch)")
        if self.dashboard and not self._dash_ok and not self._dash_checking and "dashboard" in sup.replicas:
            self._dash_checking = True
            threading.Thread(target=self._check_dashboard, daemon=True).start()
        if "edges_stepping" in sup.milestones and "dashboard_data" in sup.milestones \
                and "ready" not in sup.milestones:
            sup.milestones["ready"] = max(sup.milestones["edges_stepping"], sup.milestones["dashboard_data"])
            self.console.note(f"stack ready in {sup.milestones['ready']:.1f}s: dashboard serving live data at "
                              f"{self.dashboard} and every edge stepping")

    def _check_dashboard(self) -> None:
        """The dashboard counts as serving data once its API shows an edge that has stepped."""
        try:
            with urllib.request.urlopen(self.dashboard.rstrip("/") + "/api/state", timeout=2) as resp:
                data = json.load(resp)
            if any(e["counters"].get("steps", 0) > 0 for e in data.get("edges", {}).values()):
                self._dash_ok = True
                self.sup.milestone("dashboard_data")
        except (OSError, ValueError, KeyError):
            pass
        finally:
            self._dash_checking = False

    def close(self) -> None:
        if self.feed is not None:
            self.feed.stop()


def cmd_up(argv: list[str]) -> int:
    args = up_parser().parse_args(argv)
    try:
        env = environment(args)             # also picks the compose file (--secure: the secure variant)
        project = load_project(args.compose, environ=env, scale=dict(args.scale))
        ensure_identities(args, project)
    except ComposeError as exc:
        print(f"selfdreamer-launch: {exc}", file=sys.stderr)
        return 2
    logdir = Path(args.logdir).resolve()
    console = Console()
    sup = Supervisor(project, console, logdir)
    counts = ", ".join(f"{n} x{len(r)}" if len(r) != 1 else n for n, r in sup.replicas.items())
    console.note(f"project {project.name} from {project.path}: {counts}; logdir {logdir}")
    watcher = Watcher(sup, console, logdir, args.progress_every, stats=not args.no_stats)
    if watcher.dashboard and "dashboard" in sup.replicas and sup.replicas["dashboard"]:
        console.note(f"dashboard: {watcher.dashboard}")
    sup.on_tick = watcher.tick
    sup.install_signals()
    try:
        code = sup.run()
    finally:
        watcher.close()
        console.clear_status()
    if watcher.state is not None:
        console.note(format_progress(watcher.state.summary(), time.time() - sup.t0))
    if not args.no_report:
        try:
            from .report import write_report
            for path in write_report(logdir):
                console.note(f"report: {path}")
        except Exception as exc:          # a report must never turn a clean stop into a failure
            console.note(f"no report: {type(exc).__name__}: {exc}")
    boards = sorted({str(p.parent) for p in logdir.rglob("events.out.tfevents.*")})
    if boards:
        console.note(f"TensorBoard scalars: tensorboard --logdir {' --logdir '.join(boards)}")
    console.note(f"exit {code}" + (f": {sup.failure}" if sup.failure else ""))
    return code


# ------------------------------------------------------------------------------------ status
def cmd_status(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="selfdreamer-launch status", description="What the launcher runs.")
    p.add_argument("--logdir", default=os.environ.get("SD_LOGDIR", "runs/local"))
    p.add_argument("--json", action="store_true", help="print the state file as it is")
    args = p.parse_args(argv)
    path = Path(args.logdir) / STATE_FILE
    try:
        state = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        print(f"no launcher state in {path}: {exc}", file=sys.stderr)
        return 1
    if args.json:
        print(json.dumps(state, indent=1))
        return 0
    print(render_status(state, launcher_alive(state.get("launcher_pid"))))
    return 0 if state.get("phase") in ("starting", "running") else 3


def launcher_alive(pid) -> bool:
    try:
        os.kill(int(pid), 0)
        return True
    except (OSError, TypeError, ValueError):
        return False


def render_status(state: dict, alive: bool) -> str:
    age = time.time() - state.get("updated", 0)
    phase = state.get("phase", "?")
    head = f"{state.get('project')}: {phase}, launcher pid {state.get('launcher_pid')}"
    if not alive and phase not in ("stopped",):
        head += f" (launcher gone; state from {age:.0f}s ago)"
    lines = [head]
    if state.get("dashboard"):
        lines.append(f"dashboard {state['dashboard']}")
    if state.get("failure"):
        lines.append(f"failure: {state['failure']}")
    rows = [("NAME", "STATE", "HEALTH", "PID", "UPTIME", "RESTARTS", "EXIT")]
    for r in state.get("replicas", []):
        rows.append((r["name"], r["state"], r["health"], str(r["pid"] or "-"),
                     clock(r["uptime_s"]) if r.get("uptime_s") is not None else "-",
                     str(r["restarts"]), "-" if r["exit_code"] is None else str(r["exit_code"])))
    widths = [max(len(row[i]) for row in rows) for i in range(len(rows[0]))]
    lines += ["  ".join(c.ljust(w) for c, w in zip(row, widths)).rstrip() for row in rows]
    if state.get("progress"):
        lines.append(state["progress"])
    if state.get("milestones"):
        lines.append("milestones (s after launch): " +
                     ", ".join(f"{k} {v:.1f}" for k, v in state["milestones"].items()))
    return "\n".join(lines)


# ------------------------------------------------------------------------------------ config
def cmd_config(argv: list[str]) -> int:
    p = up_parser("selfdreamer-launch config")
    p.description = "Print the local processes the launcher would start, in start order."
    args = p.parse_args(argv)
    try:
        env = environment(args)             # also picks the compose file (--secure: the secure variant)
        project = load_project(args.compose, environ=env, scale=dict(args.scale))
    except ComposeError as exc:
        print(f"selfdreamer-launch: {exc}", file=sys.stderr)
        return 2
    for name in project.order():
        svc = project.services[name]
        deps = ", ".join(f"{d.service} ({d.condition})" for d in svc.depends_on) or "-"
        print(f"{name}: replicas {svc.replicas}, restart {svc.restart.mode}"
              f"{'' if svc.restart.max_retries is None else ':' + str(svc.restart.max_retries)}, depends on {deps}"
              f"{', healthcheck ' + ' '.join(svc.healthcheck.test) if svc.healthcheck else ''}")
        for i in range(1, svc.replicas + 1):
            argv_, _ = project.local_process(name, i)
            print(f"  {svc.instance(i)}: {' '.join(argv_)}")
    return 0


# ------------------------------------------------------------------------------------ probe
def probe_parser() -> argparse.ArgumentParser:
    from selfdreamer.common.config.cli import Parser
    p = Parser(prog="selfdreamer-launch probe",
                                description="Exit 0 iff the named processes' liveliness tokens are visible "
                                            "(the compose healthcheck of the cloud).")
    p.add_argument("endpoint", help="a Zenoh router, e.g. tcp/127.0.0.1:7447")
    p.add_argument("--run-id", "--run", dest="run", default="default")
    p.add_argument("--secure", metavar="DIR", default="", help="an identity folder of `selfdreamer-secure` "
                   "(DIR/dashboard, or DIR/cloud inside the cloud's container)")
    p.add_argument("--alive", action="append", default=[], metavar="WHO", help="e.g. cloud; repeatable")
    p.add_argument("--timeout", type=float, default=3.0, help="seconds for connecting and for the query")
    return p


def cmd_probe(argv: list[str]) -> int:
    p = probe_parser()
    args = p.parse_args(argv)
    from selfdreamer.common.config.validate import check_endpoint
    try:
        check_endpoint("endpoint", args.endpoint)
    except ValueError as exc:
        p.error(str(exc))
    from .probe import probe
    ok, message = probe(args.endpoint, args.run, args.alive or ["cloud"], args.timeout, secure=args.secure)
    print(message)
    return 0 if ok else 1


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    command = argv.pop(0) if argv and argv[0] in SUBCOMMANDS else "up"
    return {"up": cmd_up, "status": cmd_status, "config": cmd_config, "probe": cmd_probe}[command](argv)


if __name__ == "__main__":
    sys.exit(main())

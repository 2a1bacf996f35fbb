"""The live dashboard: a Zenoh client of the run's statistics, served over HTTP on this machine.

    python -m selfdreamer.deploy.dashboard --connect tcp/127.0.0.1:7447 --run default --http 127.0.0.1:8080 \
        [--logdir runs/local/cloud]

GET /              the page (deploy/static/index.html; charts by static/app.js with the vendored uPlot)
GET /static/NAME   its files
GET /api/state     everything the page draws, as JSON (RunState.snapshot()), history included
GET /api/history   the curves alone (RunState.history()): cloud series, train and eval curves, edges
GET /healthz       200 once the HTTP side runs (JSON: connected to Zenoh or not, messages seen)

The standard library's ThreadingHTTPServer is enough for a page that one person polls every two
seconds, and it adds no dependency. Live data come over Zenoh only (see statsfeed.py); the history
is every message since this process started and, with --logdir (the cloud's logdir, or the
launcher's, which holds cloud/), the cloud's metrics.jsonl read once at start, so a reload, or a
dashboard restarted in the middle of a run, shows the whole curve. Away from the cloud's disk there
is no file to read: the history then starts when the dashboard did. It prints its address as soon
as it serves.
"""
from __future__ import annotations

import argparse
import json
import mimetypes
import signal
import sys
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

from .state import RunState

STATIC = Path(__file__).resolve().parent.parent / "static"     # deploy/static: package data of selfdreamer.deploy


def make_handler(state: RunState):
    class Handler(BaseHTTPRequestHandler):
        server_version = "selfdreamer-dashboard"

        def do_GET(self) -> None:        # noqa: N802 (http.server's naming)
            path = self.path.split("?", 1)[0]
            if path == "/api/state":
                self._send(200, json.dumps(state.snapshot()).encode(), "application/json")
            elif path == "/api/history":
                self._send(200, json.dumps(state.history()).encode(), "application/json")
            elif path == "/healthz":
                body = {"ok": True, "connected": state.connected, "messages": state.messages}
                self._send(200, json.dumps(body).encode(), "application/json")
            elif path in ("/", "/index.html"):
                self._file(STATIC / "index.html")
            elif path.startswith("/static/"):
                self._file(STATIC / path[len("/static/"):])
            else:
                self._send(404, b"not found\n", "text/plain")

        def _file(self, path: Path) -> None:
            path = path.resolve()
            if STATIC not in path.parents or not path.is_file():     # no ../ escapes
                self._send(404, b"not found\n", "text/plain")
                return
            kind = mimetypes.guess_type(path.name)[0] or "application/octet-stream"
            self._send(200, path.read_bytes(), kind)

        def _send(self, code: int, body: bytes, kind: str) -> None:
            self.send_response(code)
            self.send_header("Content-Type", kind + ("; charset=utf-8" if kind.startswith(("text", "application/j")) else ""))
            self.send_header("Content-Length", str(len(body)))
            self.send_header("Cache-Control", "no-store")
            self.end_headers()
            self.wfile.write(body)

        def log_message(self, fmt, *args) -> None:     # one line per request would drown the logs
            pass

    return Handler


def serve(state: RunState, host: str, port: int) -> ThreadingHTTPServer:
    """Start the HTTP server in a daemon thread; port 0 picks a free one (see server.server_port)."""
    httpd = ThreadingHTTPServer((host, port), make_handler(state))
    httpd.daemon_threads = True
    threading.Thread(target=httpd.serve_forever, name="dashboard-http", daemon=True).start()
    return httpd


def parse_args(argv=None) -> argparse.Namespace:
    from selfdreamer.common.config import cli
    from selfdreamer.common.config.validate import check_endpoint
    p = cli.parser("selfdreamer-dashboard", __doc__.split("\n")[0])
    p.add_argument("--connect", default="tcp/127.0.0.1:7447", metavar="ENDPOINT",
                   help="the cloud's Zenoh endpoint (default: tcp/127.0.0.1:7447)")
    p.add_argument("--run-id", "--run", dest="run", default="default", help="run id (keys selfdreamer/<run>/...)")
    p.add_argument("--secure", metavar="DIR", default="", help="read-only identity folder from "
                   "`selfdreamer-secure init` (DIR/dashboard); needs a tls/ or quic/ --connect")
    p.add_argument("--http", default="127.0.0.1:8080", metavar="HOST:PORT",
                   help="where to serve (port 0: any free port); 0.0.0.0 serves every interface")
    p.add_argument("--max-points", type=int, default=600, help="points kept per time series")
    p.add_argument("--logdir", default="", help="the cloud's logdir (or the launcher's, with cloud/ in "
                   "it): its metrics.jsonl is read at start, for the history from before the dashboard")
    cli.add_log_level(p)
    args = p.parse_args(argv)
    try:
        check_endpoint("--connect", args.connect)
    except ValueError as exc:
        p.error(str(exc))
    host, _, port = args.http.rpartition(":")
    if not host or not port.isdigit():
        p.error(f"--http: expected HOST:PORT, got {args.http!r}")
    args.host, args.port = host, int(port)
    return args


def metrics_file(logdir: str) -> Path | None:
    """<logdir>/metrics.jsonl, else <logdir>/cloud/metrics.jsonl (a launcher's logdir); None if neither."""
    for path in (Path(logdir) / "metrics.jsonl", Path(logdir) / "cloud" / "metrics.jsonl"):
        if path.is_file():
            return path
    return None


def load_history(state: RunState, logdir: str) -> str:
    """Seed `state` from the cloud's metrics.jsonl below `logdir`; returns a line saying what it read."""
    path = metrics_file(logdir)
    if path is None:
        return f"no metrics.jsonl in {logdir} (yet): the history starts now"
    from selfdreamer.common.metrics import read_metrics
    try:
        n = state.load_metrics(read_metrics(path), str(path))
    except OSError as exc:
        return f"cannot read {path}: {exc}"
    return f"history from {path}: {n} records"


def main(argv=None) -> int:
    args = parse_args(argv)
    from ..statsfeed import StatsFeed        # imports the transport (zenoh) only when really serving
    state = RunState(args.run, max_points=args.max_points)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    try:
        feed = StatsFeed(args.connect, args.run, state, secure=args.secure)
    except (ValueError, OSError) as exc:
        print(f"dashboard: {exc}", file=sys.stderr, flush=True)
        return 2
    try:
        httpd = serve(state, args.host, args.port)
    except OSError as exc:
        print(f"dashboard: cannot serve on {args.http}: {exc}", file=sys.stderr, flush=True)
        return 2
    shown = "127.0.0.1" if args.host in ("0.0.0.0", "") else args.host
    print(f"dashboard: serving http://{shown}:{httpd.server_port}/ (run {args.run!r}, "
          f"statistics from {args.connect})", flush=True)
    if args.logdir:                          # before the feed: the file's records are the older ones
        print(f"dashboard: {load_history(state, args.logdir)}", flush=True)
    feed.start()
    try:
        while not stop.wait(0.5):
            if feed.error:
                print(f"dashboard: {feed.error}", file=sys.stderr, flush=True)
                return 1
    finally:
        httpd.shutdown()
        feed.stop()
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""A byte-counting TCP relay: the independent meter of what crosses the wire.

Put it between an edge and the router (`edge --server tcp/127.0.0.1:<relay>` -> relay -> router)
and it counts every byte in each direction, zenoh framing included, without knowing zenoh.

    python -m selfdreamer.deploy.relay --listen 127.0.0.1:17500 --target 127.0.0.1:7447 \
        --report counts.json [--deadline 600]

`counts.json` is rewritten (atomically) every second and on exit:
{"up": bytes client->target, "down": bytes target->client, "connections": n, "time": t}.
"""
from __future__ import annotations

import argparse
import json
import os
import random
import selectors
import signal
import socket
import threading
import time


_handed: set[int] = set()             # ports this process handed out from SD_PORT_RANGE


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port free on `host` now. With SD_PORT_RANGE=LO-HI in the environment (the test suite
    gives each parallel worker its own range, tests/conftest.py) it is drawn from that range and
    never handed out twice by one process, so that parallel callers cannot pick the same port
    between one's choice and its bind; otherwise the kernel picks it."""
    span = os.environ.get("SD_PORT_RANGE")
    if not span:
        with socket.socket() as s:
            s.bind((host, 0))
            return s.getsockname()[1]
    try:
        lo, hi = (int(x) for x in span.split("-"))
        assert 1024 <= lo <= hi <= 65535
    except (ValueError, AssertionError):
        raise ValueError(f"SD_PORT_RANGE={span!r}: expected LO-HI, 1024 <= LO <= HI <= 65535") from None
    rng = random.Random()
    for _ in range(4 * (hi - lo + 1)):
        port = rng.randint(lo, hi)
        if port in _handed:
            continue
        with socket.socket() as s:
            try:
                s.bind((host, port))
            except OSError:
                continue
        _handed.add(port)
        return port
    raise OSError(f"no free port left in SD_PORT_RANGE={span}")


def _split(addr: str) -> tuple[str, int]:
    host, _, port = addr.rpartition(":")
    return host.strip("[]") or "127.0.0.1", int(port)


class Relay:
    """Accepts on `listen`, opens one upstream connection per client, copies both ways."""

    def __init__(self, listen: tuple[str, int], target: tuple[str, int]):
        self.target = target
        self.up = self.down = self.connections = 0
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._server = socket.create_server(listen, reuse_port=False)
        self._server.settimeout(0.2)
        self.port = self._server.getsockname()[1]
        self._threads: list[threading.Thread] = []

    def counts(self) -> dict:
        with self._lock:
            return {"up": self.up, "down": self.down, "connections": self.connections, "time": time.time()}

    def serve_forever(self) -> None:
        while not self._stop.is_set():
            try:
                client, _ = self._server.accept()
            except socket.timeout:
                continue
            except OSError:
                break
            try:
                upstream = socket.create_connection(self.target, timeout=2.0)
            except OSError:
                client.close()             # target down: the client sees a refused link and retries
                continue
            with self._lock:
                self.connections += 1
            t = threading.Thread(target=self._pump, args=(client, upstream), daemon=True)
            t.start()
            self._threads.append(t)

    def _pump(self, client: socket.socket, upstream: socket.socket) -> None:
        for s in (client, upstream):
            s.setblocking(False)
            s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        sel = selectors.DefaultSelector()
        sel.register(client, selectors.EVENT_READ, (upstream, "up"))
        sel.register(upstream, selectors.EVENT_READ, (client, "down"))
        try:
            while not self._stop.is_set():
                for key, _ in sel.select(timeout=0.2):
                    dst, direction = key.data
                    try:
                        data = key.fileobj.recv(1 << 20)
                    except (BlockingIOError, InterruptedError):
                        continue
                    if not data:
                        return
                    dst.setblocking(True)
                    dst.sendall(data)
                    dst.setblocking(False)
                    with self._lock:
                        setattr(self, direction, getattr(self, direction) + len(data))
        except OSError:
            return
        finally:
            sel.close()
            client.close()
            upstream.close()

    def stop(self) -> None:
        self._stop.set()
        self._server.close()


def _write(path: str, counts: dict) -> None:
    tmp = f"{path}.tmp"
    with open(tmp, "w") as fh:
        json.dump(counts, fh)
    os.replace(tmp, path)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--listen", required=True, help="host:port to accept on")
    ap.add_argument("--target", required=True, help="host:port to forward to")
    ap.add_argument("--report", required=True, help="JSON file with the byte counts")
    ap.add_argument("--deadline", type=float, default=3600.0, help="exit after this many seconds")
    args = ap.parse_args(argv)
    relay = Relay(_split(args.listen), _split(args.target))
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    threading.Thread(target=relay.serve_forever, daemon=True).start()
    end = time.monotonic() + args.deadline
    try:
        while not stop.is_set() and time.monotonic() < end:
            _write(args.report, relay.counts())
            stop.wait(1.0)
    finally:
        relay.stop()
        _write(args.report, relay.counts())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Headless Chromium (Debian's `chromium` package) for dashboard tests, on a closed network."""
from __future__ import annotations

import re
import shutil
import subprocess
import tempfile
from pathlib import Path

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
# No GPU, no sandbox (root in CI), and nothing that reaches for the network on its own.
FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync",
         "--disable-dev-shm-usage", "--hide-scrollbars", "--window-size=1400,900"]
ARTIFACTS = Path(__file__).resolve().parents[1] / "runs" / "test-artifacts"


def chromium(url: str, *extra: str, timeout: float = 90) -> str:
    with tempfile.TemporaryDirectory(prefix="sd-chromium-") as profile:
        out = subprocess.run([CHROMIUM, *FLAGS, f"--user-data-dir={profile}", *extra, url],
                             capture_output=True, text=True, timeout=timeout)
    if out.returncode != 0:
        raise AssertionError(f"chromium exited {out.returncode}: {out.stderr[-2000:]}")
    return out.stdout


def dump_dom(url: str, budget_ms: int = 6000) -> str:
    """The DOM after the page's timers ran for `budget_ms` of virtual time."""
    return chromium(url, f"--virtual-time-budget={budget_ms}", "--dump-dom")


def screenshot(url: str, path: Path, budget_ms: int = 6000) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    chromium(url, f"--virtual-time-budget={budget_ms}", f"--screenshot={path}")
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", path
    return path


def chart_points(dom: str) -> dict[str, int]:
    """data-chart name -> data-points, from the dumped DOM."""
    out = {}
    for tag in re.findall(r"<canvas[^>]*>", dom):
        name = re.search(r'data-chart="([^"]+)"', tag)
        points = re.search(r'data-points="(\d+)"', tag)
        if name and points:
            out[name.group(1)] = int(points.group(1))
    return out


def body_attr(dom: str, name: str) -> str | None:
    m = re.search(r"<body[^>]*\b" + re.escape(name) + r'="([^"]*)"', dom)
    return m.group(1) if m else None

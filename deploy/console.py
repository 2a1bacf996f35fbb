"""The launcher's terminal: service log lines prefixed like `docker compose up`, one progress line.

On a TTY each instance gets a colour and the progress line stays at the bottom, redrawn after every
log line. Otherwise nothing is coloured and the progress is an ordinary `progress | ...` line that
the caller prints every N seconds.
"""
from __future__ import annotations

import shutil
import sys
import threading
from typing import TextIO

COLOURS = (36, 33, 32, 35, 34, 96, 93, 92, 95, 94)     # cyan, yellow, green, magenta, blue, bright ...


class Console:
    def __init__(self, stream: TextIO | None = None, colour: bool | None = None):
        self.stream = stream or sys.stdout
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.colour = self.tty if colour is None else colour
        self.width = 8
        self._status = ""
        self._lock = threading.Lock()
        self._colours: dict[str, int] = {}

    def register(self, names: list[str]) -> None:
        """Fix the prefix width and the colour of every instance name up front."""
        for name in names:
            self._colours.setdefault(name, COLOURS[len(self._colours) % len(COLOURS)])
        self.width = max([self.width, *map(len, names)])

    def _prefix(self, name: str) -> str:
        text = name.ljust(self.width)
        code = self._colours.get(name)
        return f"\033[{code}m{text} |\033[0m" if self.colour and code else f"{text} |"

    def line(self, name: str, text: str) -> None:
        self._write(f"{self._prefix(name)} {text}\n")

    def note(self, text: str) -> None:
        """The launcher's own messages."""
        self.line("launch", text)

    def status(self, text: str) -> None:
        """Replace the progress line (TTY) or print it as a line of its own."""
        with self._lock:
            if not self.tty:
                self.stream.write(f"{'progress'.ljust(self.width)} | {text}\n")
                self.stream.flush()
                return
            self._status = text
            self._draw()

    def clear_status(self) -> None:
        with self._lock:
            if self.tty and self._status:
                self.stream.write("\r\033[K")
                self.stream.flush()
            self._status = ""

    def _write(self, text: str) -> None:
        with self._lock:
            if self.tty and self._status:
                self.stream.write("\r\033[K")
            self.stream.write(text)
            if self.tty and self._status:
                self._draw()
            self.stream.flush()

    def _draw(self) -> None:
        cols = shutil.get_terminal_size((120, 24)).columns
        text = self._status[: max(10, cols - 1)]
        self.stream.write(f"\r\033[K\033[1m{text}\033[0m" if self.colour else f"\r\033[K{text}")
        self.stream.flush()

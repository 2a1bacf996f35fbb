"""Numbers for people: 12.3k, 4.5 MB (SI units, as the dashboard shows them)."""
from __future__ import annotations


def human(n: float | None) -> str:
    if n is None:
        return "-"
    a = abs(n)
    for div, unit in ((1e9, "G"), (1e6, "M"), (1e3, "k")):
        if a >= div:
            return f"{n / div:.{0 if a >= 10 * div else 1}f}{unit}"
    return f"{n:.0f}" if a >= 100 or float(n).is_integer() else f"{n:.1f}"


def human_bytes(n: float | None) -> str:
    if n is None:
        return "-"
    for div, unit in ((1e9, "GB"), (1e6, "MB"), (1e3, "kB")):      # SI, as the dashboard
        if abs(n) >= div:
            return f"{n / div:.{0 if abs(n) >= 10 * div else 1}f} {unit}"
    return f"{n:.0f} B"

"""Parallel workers (pytest-xdist, `bash tests/run.sh` runs the files on `-n auto` workers) each
draw the ports their stacks listen on from a range of their own (SD_PORT_RANGE, read by
deploy/relay.py free_port, also in the child processes the tests start), so that two workers never
pick the same port between one's choice and its bind."""
import os

_worker = os.environ.get("PYTEST_XDIST_WORKER", "")
if _worker.startswith("gw") and _worker[2:].isdigit():
    _count = max(1, int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1")))
    _span = (32000 - 10000) // _count                 # below Linux's ephemeral range (32768-60999)
    _lo = 10000 + int(_worker[2:]) * _span
    os.environ["SD_PORT_RANGE"] = f"{_lo}-{_lo + _span - 1}"


def pytest_collection_modifyitems(session, config, items):
    """Files with `slow` tests first (their order kept otherwise): with the files spread over
    parallel workers (--dist loadfile) the long ones start early instead of ending the run alone."""
    slow_files = {item.path for item in items if item.get_closest_marker("slow") is not None}
    items.sort(key=lambda item: item.path not in slow_files)

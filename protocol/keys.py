"""Every Zenoh key expression of the system is built here, and nowhere else.

All keys live under ``selfdreamer/{run_id}/``, so several runs can share one router without
seeing each other's traffic. The parts we insert (run ids, edge ids, ...) are validated against a
whitelist: ASCII letters, digits, '.', '_' and '-', first character a letter or digit, at most
MAX_ID_LEN characters. That excludes every character Zenoh gives a meaning to ('/', '*', '$', '#',
'?'), whitespace, and path tricks such as '..' as a whole id (ids also become file names in the
cloud's chunk store).

| function                 | key expression                            | used for                        |
|--------------------------|-------------------------------------------|---------------------------------|
| ingest(run, edge)        | selfdreamer/{run}/ingest/{edge}           | edge -> cloud chunks (query+ack) |
| ingest_all(run)          | selfdreamer/{run}/ingest/*                | the cloud's ingest queryable    |
| weights(run)             | selfdreamer/{run}/weights                 | cloud publishes new weights     |
| weights_latest(run)      | selfdreamer/{run}/weights/latest          | queryable: the newest weights   |
| alive(run, who)          | selfdreamer/{run}/alive/{who}             | liveliness token of a process   |
| alive_all(run)           | selfdreamer/{run}/alive/*                 | liveliness subscriber           |
| edge_stats(run, edge)    | selfdreamer/{run}/stats/edge/{edge}       | EdgeStats                       |
| edge_stats_all(run)      | selfdreamer/{run}/stats/edge/*            | dashboard / cloud subscriber    |
| cloud_stats(run)         | selfdreamer/{run}/stats/cloud             | CloudStats                      |
| eval_request(run)        | selfdreamer/{run}/eval/request            | EvalRequest (cloud -> edges)    |
| eval_result(run, edge)   | selfdreamer/{run}/eval/result/{edge}      | EvalResult (edge -> cloud)      |
| eval_result_all(run)     | selfdreamer/{run}/eval/result/*           | the cloud's result subscriber   |

``who_of(run, key)`` goes the other way: the id at the end of a per-process key built above.
"""
import re

from .errors import ProtocolError, short

PREFIX = "selfdreamer"
MAX_ID_LEN = 128
_ID = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]*")
# channels whose last chunk is a process id (edge id, or "cloud" for alive)
_PER_WHO = {("ingest",), ("alive",), ("stats", "edge"), ("eval", "result")}


def check_id(field: str, value) -> str:
    """Return ``value`` if it is a valid id, else raise ProtocolError naming ``field``."""
    if not isinstance(value, str):
        raise ProtocolError(field, f"expected str, got {type(value).__name__} {short(value)}")
    if not 1 <= len(value) <= MAX_ID_LEN:
        raise ProtocolError(field, f"length {len(value)} not in 1..{MAX_ID_LEN}: {short(value)}")
    if not _ID.fullmatch(value):
        raise ProtocolError(field, f"{short(value)} may only use A-Z a-z 0-9 . _ - "
                                   "(and must start with a letter or digit)")
    return value


def _key(run: str, *parts: str) -> str:
    return "/".join((PREFIX, check_id("run_id", run), *parts))


def ingest(run: str, edge: str) -> str:
    return _key(run, "ingest", check_id("edge_id", edge))


def ingest_all(run: str) -> str:
    return _key(run, "ingest", "*")


def weights(run: str) -> str:
    return _key(run, "weights")


def weights_latest(run: str) -> str:
    return _key(run, "weights", "latest")


def alive(run: str, who: str) -> str:
    return _key(run, "alive", check_id("who", who))


def alive_all(run: str) -> str:
    return _key(run, "alive", "*")


def edge_stats(run: str, edge: str) -> str:
    return _key(run, "stats", "edge", check_id("edge_id", edge))


def edge_stats_all(run: str) -> str:
    return _key(run, "stats", "edge", "*")


def cloud_stats(run: str) -> str:
    return _key(run, "stats", "cloud")


def eval_request(run: str) -> str:
    return _key(run, "eval", "request")


def eval_result(run: str, edge: str) -> str:
    return _key(run, "eval", "result", check_id("edge_id", edge))


def eval_result_all(run: str) -> str:
    return _key(run, "eval", "result", "*")


def who_of(run: str, key) -> str:
    """The trailing id of a per-process key of ``run`` (ingest, alive, edge stats, eval result).

    A subscriber on a wildcard key uses it to learn which edge a sample came from; anything that is
    not such a key of this run raises ProtocolError.
    """
    key = str(key)
    parts = key.split("/")
    if len(parts) < 4 or parts[0] != PREFIX or parts[1] != check_id("run_id", run):
        raise ProtocolError("key", f"{short(key)} is not a key of run {run!r}")
    if tuple(parts[2:-1]) not in _PER_WHO:
        raise ProtocolError("key", f"{short(key)} is not a per-process key")
    return check_id("key", parts[-1])

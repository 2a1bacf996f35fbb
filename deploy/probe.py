"""Is a process of the run up? It is when its liveliness token is visible on the router.

    ok, message = probe("tcp/127.0.0.1:7447", run="default", who=["cloud"], timeout=3.0)

The cloud declares keys.alive(run, "cloud") once it serves (it is also the router), so this is the
compose healthcheck of the cloud service and what the launcher waits for before starting edges.
"""
from __future__ import annotations

from selfdreamer.protocol import keys
from selfdreamer.protocol.transport import SessionSpec, Transport, TransportError

from .statsfeed import secure_kwargs


def probe(endpoint: str, run: str, who: list[str], timeout: float = 3.0, secure: str = "") -> tuple[bool, str]:
    wanted = {keys.alive(run, w): w for w in who}
    try:
        spec = SessionSpec(mode="client", connect=(endpoint,), open_timeout_s=timeout,
                           **secure_kwargs(secure, endpoint))
    except (TransportError, ValueError) as exc:
        return False, f"probe: {exc}"
    try:
        with Transport.open(spec) as net:
            seen = set(net.alive(keys.alive_all(run), timeout=timeout))
    except TransportError as exc:
        return False, f"no router at {endpoint}: {exc}"
    missing = [w for key, w in wanted.items() if key not in seen]
    if missing:
        return False, f"not alive on {endpoint} (run {run}): {', '.join(missing)}"
    return True, f"alive on {endpoint} (run {run}): {', '.join(who)}"

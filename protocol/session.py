"""What a zenoh session is opened with: mode, endpoints, limits and TLS, checked before any
zenoh call (this module does not import zenoh; transport.py turns a SessionSpec into its config).

Endpoints are `<protocol>/<address>`: tcp/HOST:PORT (the default), tls/HOST:PORT or quic/HOST:PORT.
tls and quic need certificates (PEM files):
- every node that connects to a tls/quic endpoint: `tls_root_ca`, the CA that signed the router's
  certificate (the router's name or address must be in that certificate's subjectAltName);
- every node that listens on one: `tls_certificate` and `tls_private_key`;
- with `tls_mtls`, connecting nodes also present `tls_certificate` / `tls_private_key`, and
  listeners accept only clients whose certificate the CA signed.
"""
from __future__ import annotations

import os
from dataclasses import dataclass, field
from typing import Callable, Optional

MODES = ("router", "client", "peer")
SECURE = ("tls", "quic")           # endpoint protocols that need certificates


class TransportError(RuntimeError):
    """A session could not be opened or is misconfigured; the message says which setting."""


@dataclass(frozen=True)
class SessionSpec:
    mode: str = "peer"                         # router (embedded), client (of routers) or peer
    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    shared_memory: bool = False                # off: loopback then behaves like a network
    max_message_bytes: int = 64 << 20          # zenoh silently drops bigger messages on receive
    lease_ms: int = 3000                       # how fast a hung peer is declared gone
    tx_queue_data: int = 16                    # batches queued per link; 16 helps MB-sized traffic
    open_timeout_s: float = 30.0               # client mode: retry open() this long (router down)
    tls_root_ca: str = ""                      # PEM: CA of the routers' certificates (tls/quic connect)
    tls_certificate: str = ""                  # PEM: this node's certificate (tls/quic listen; mTLS)
    tls_private_key: str = ""                  # PEM: its private key
    tls_mtls: bool = False                     # mutual TLS: clients present certificates too
    access_control: str = ""                   # router: zenoh `access_control` block, JSON (protocol/acl.py)
    gossip: bool = True                        # peer discovery; off: talk to the configured routers only
    # router: called every ACL_POLL_S seconds; a new access control (JSON) reopens the session with it
    # (common/admission.py: revocations and the cloud's list of edges, applied without a restart)
    access_control_reload: Optional[Callable[[], Optional[str]]] = field(default=None, compare=False, repr=False)

    def __post_init__(self):
        if self.mode not in MODES:
            raise TransportError(f"mode: expected one of {MODES}, got {self.mode!r}")
        for ep in (*self.listen, *self.connect):
            if "/" not in ep:
                raise TransportError(f"endpoint {ep!r}: expected <protocol>/<address>, e.g. tcp/127.0.0.1:7447")
        if self.max_message_bytes < 1 << 16:
            raise TransportError(f"max_message_bytes: at least 64 KiB, got {self.max_message_bytes}")
        self._check_tls()

    def _check_tls(self) -> None:
        for name in ("tls_root_ca", "tls_certificate", "tls_private_key"):
            path = getattr(self, name)
            if path and not os.path.isfile(path):
                raise TransportError(f"{name}: no such file {path!r}")
        if bool(self.tls_certificate) != bool(self.tls_private_key):
            raise TransportError("tls_certificate and tls_private_key: give both or neither, got "
                                 f"{self.tls_certificate!r} and {self.tls_private_key!r}")
        secure_listen = [ep for ep in self.listen if ep.split("/", 1)[0] in SECURE]
        secure_connect = [ep for ep in self.connect if ep.split("/", 1)[0] in SECURE]
        if secure_listen and not self.tls_certificate:
            raise TransportError(f"listen {secure_listen[0]!r}: tls/quic endpoints need tls_certificate "
                                 "and tls_private_key (PEM files)")
        if secure_connect and not self.tls_root_ca:
            raise TransportError(f"connect {secure_connect[0]!r}: tls/quic endpoints need tls_root_ca "
                                 "(the PEM file of the CA that signed the router's certificate)")
        if self.tls_mtls and not self.tls_certificate:
            raise TransportError("tls_mtls: mutual TLS needs this node's tls_certificate and tls_private_key")
        if self.access_control and not (self.mode == "router" and self.tls_mtls):
            # subjects are certificate common names: without mTLS nobody would match, and a
            # client or peer does not route for others, so its ACL would protect nothing
            raise TransportError("access_control: needs mode 'router' with tls_mtls")

    def uses_tls(self) -> bool:
        return any(ep.split("/", 1)[0] in SECURE for ep in (*self.listen, *self.connect))

"""How the cloud opens its Zenoh session: the endpoints, and with --secure its identity (mTLS), the
embedded router's access control and the signer of the weights.

    ident = load_cloud_identity(cfg.transport.secure)     # DIR/cloud of `selfdreamer-secure init`
    spec = session_spec(cfg, ident)                       # client of --connect routers, or the router
    signer = make_signer(ident)
"""
from __future__ import annotations

import logging

from selfdreamer.common.config.net import check_secure_endpoints, session_kwargs

log = logging.getLogger("selfdreamer.cloud")


def load_cloud_identity(folder: str):
    """The cloud's identity of --secure, checked: role, and a signing key that matches its public half."""
    from selfdreamer.common.identity import load_identity
    ident = load_identity(folder)
    if ident.role != "cloud":
        raise ValueError(f"transport.secure: {folder} holds the identity {ident.name!r} ({ident.role}); "
                         "the cloud needs DIR/cloud")
    return ident


def make_signer(ident):
    """The weights signer (load_identity has checked that it pairs with the edges' public key)."""
    from selfdreamer.protocol.signing import Signer, load_signing_key
    signer = Signer(load_signing_key(ident.signing_key))
    log.info("weights are signed with key %s", signer.key_id)
    return signer


def session_spec(cfg, ident=None):
    """Client of --connect routers, or the embedded router; with an identity, mTLS and access control."""
    from selfdreamer.protocol.session import SessionSpec
    kw = session_kwargs(cfg.transport, ident)
    if cfg.cloud.connect:
        if ident is not None:
            check_secure_endpoints("cloud.connect", cfg.cloud.connect)
        return SessionSpec(mode="client", connect=tuple(cfg.cloud.connect), **kw)
    # transport.listen adds endpoints (e.g. tls/... beside tcp/...); transport.connect joins a router mesh
    listen = (cfg.cloud.listen, *cfg.transport.listen)
    if ident is not None:
        check_secure_endpoints("cloud.listen", (*listen, *cfg.transport.connect))
        kw["access_control"] = router_access_control(ident)
        from selfdreamer.common.admission import AdmissionWatch    # revocations etc., applied live
        kw["access_control_reload"] = AdmissionWatch(ident.folder, kw["access_control"], ident.common_name)
    return SessionSpec(mode="router", listen=listen, connect=tuple(cfg.transport.connect), **kw)


def router_access_control(ident) -> str:
    """The router's access control (JSON) from the identities the cloud's folder lists."""
    from selfdreamer.common.admission import access_control_json
    log.info("access control: default deny; edges %s; readers %s", ", ".join(ident.edges) or "none",
             ", ".join(ident.readers) or "none")
    return access_control_json(ident)   # the exact certificates pinned in edges/ and readers/

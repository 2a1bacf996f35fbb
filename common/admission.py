"""Who a secure router admits, from the cloud's identity folder, and again whenever it changes.

    acl = access_control_json(ident)                     # the router's access control (JSON)
    SessionSpec(mode="router", ..., access_control=acl,
                access_control_reload=AdmissionWatch(ident.folder, acl))

The subjects are the exact common names of the certificates in cloud/edges/ and cloud/readers/
that revoked.json does not list (common/identity.py), and the cloud's own. `AdmissionWatch` is
what the transport polls (protocol/transport.py, every second): it looks at those files' names,
sizes, times and inodes, and once a change has held still for one poll it reads the folder again
and returns the new access control, which the router then reopens with. So `selfdreamer-secure
revoke`, a new edges/<id>.pem or a removed one take effect within about 3 s, without a restart.
A folder that cannot be read then (a half-copied certificate, a broken revoked.json) admits
nobody but the cloud until it is fixed: a revocation must never be lost to a typo.
"""
from __future__ import annotations

import glob
import json
import logging
import os

from selfdreamer.protocol.acl import access_control

from .identity import CA, CERT, REVOKED, IdentityError, load_identity

log = logging.getLogger(__name__)


def access_control_of(ident) -> dict:
    """The router's access control for a cloud identity (loaded with or without its signing key)."""
    by_role: dict[str, dict[str, list[str]]] = {"edge": {}, "reader": {}}
    for role, name, cn in ident.admitted:
        by_role[role].setdefault(name, []).append(cn)
    return access_control(by_role["edge"], by_role["reader"], cloud=[ident.common_name])


def access_control_json(ident) -> str:
    return json.dumps(access_control_of(ident))


def folder_state(folder: str) -> tuple:
    """What a change of the admitted set shows up in: the files' names, sizes, mtimes and inodes."""
    paths = [os.path.join(folder, n) for n in (REVOKED, CERT, CA)]
    for sub in ("edges", "readers"):
        paths += sorted(glob.glob(os.path.join(glob.escape(folder), sub, "*.pem")))
    out = []
    for path in paths:
        try:
            st = os.stat(path)
        except OSError:
            continue
        out.append((path, st.st_size, st.st_mtime_ns, st.st_ino))
    return tuple(out)


class AdmissionWatch:
    """SessionSpec.access_control_reload for a secure router: the new access control once the
    cloud folder changed, else None."""

    def __init__(self, folder: str, current: str, cloud_common_name: str = ""):
        self.folder, self._current = os.path.abspath(folder), current
        self._cloud = cloud_common_name or json.loads(current)["subjects"][0]["cert_common_names"][0]
        self._applied = folder_state(self.folder)
        self._pending: tuple | None = None

    def __call__(self) -> str | None:
        state = folder_state(self.folder)
        if state == self._applied:
            self._pending = None
            return None
        if state != self._pending:            # changing right now (a copy in progress): look again next poll
            self._pending = state
            return None
        self._applied, self._pending = state, None
        try:
            ident = load_identity(self.folder, signing=False)
            acl = access_control_json(ident)
            log.info("%s changed: admitting edges %s; readers %s", self.folder, ", ".join(ident.edges) or "none",
                     ", ".join(ident.readers) or "none")
        except IdentityError as exc:
            log.error("%s; admitting nobody but the cloud until %s is fixed", exc, self.folder)
            acl = json.dumps(access_control({}, {}, cloud=[self._cloud]))
        if acl == self._current:
            return None
        self._current = acl
        return acl

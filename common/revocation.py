"""The revocation list of a secure deployment: `revoked.json` in an identity folder.

`selfdreamer-secure revoke DIR ID` writes DIR/cloud/revoked.json (and the same file into every
other identity folder of DIR); the cloud, stand-alone routers and edges read it:

    {"format": "selfdreamer-revocations", "version": 1,
     "certificates": [{"name": "edge-2", "common_name": "edge-2@5f0c1d2e3a4b5c6d",
                       "serial": "5f0c...", "sha256": "<64 hex: sha256 of the DER>",
                       "not_after": "2026-05-01T10:00:00+00:00",
                       "revoked_at": "2025-05-01T10:00:00+00:00", "reason": "stolen"}],
     "weights_keys": [{"key_id": "ab12cd34", "sha256": "<64 hex: sha256 of the raw Ed25519 key>",
                       "revoked_at": "...", "reason": ""}]}

A certificate is revoked when its sha256 or its common name is listed (the router sees only the
common name, which names one issuance: `<id>@<tag>`, see common/identity.py); a weights key when
its sha256 is. A missing file is an empty list. Entries are only ever added. Every problem raises
RevocationError, one line naming the file. No zenoh, no torch.
"""
from __future__ import annotations

import datetime as dt
import hashlib
import json
import os
import re
import time
from dataclasses import dataclass, field

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization

from .fsutil import atomic_write

FILE = "revoked.json"
FORMAT, VERSION = "selfdreamer-revocations", 1
MAX_BYTES = 4 << 20                      # ~20k entries; never slurp a huge file by mistake
_HEX64 = re.compile(r"[0-9a-f]{64}")


class RevocationError(ValueError):
    """The revocation list cannot be read or written; one line naming the file."""


def cert_sha256(cert: x509.Certificate) -> str:
    return cert.fingerprint(hashes.SHA256()).hex()


def key_sha256(public_key) -> str:
    """sha256 of a raw Ed25519 public key (the weights key); protocol/signing.key_id is its first 8."""
    raw = public_key.public_bytes(serialization.Encoding.Raw, serialization.PublicFormat.Raw)
    return hashlib.sha256(raw).hexdigest()


def _now() -> str:
    return dt.datetime.now(dt.timezone.utc).replace(microsecond=0).isoformat()


@dataclass(frozen=True)
class Revocations:
    path: str = ""
    certificates: tuple[dict, ...] = ()
    weights_keys: tuple[dict, ...] = ()
    _cert_sha: frozenset = field(default=frozenset(), repr=False, compare=False)
    _cert_cn: frozenset = field(default=frozenset(), repr=False, compare=False)
    _key_sha: frozenset = field(default=frozenset(), repr=False, compare=False)

    @classmethod
    def of(cls, path: str, certificates=(), weights_keys=()) -> "Revocations":
        certificates, weights_keys = tuple(certificates), tuple(weights_keys)
        return cls(path, certificates, weights_keys,
                   frozenset(c["sha256"] for c in certificates),
                   frozenset(c["common_name"] for c in certificates),
                   frozenset(k["sha256"] for k in weights_keys))

    def __len__(self) -> int:
        return len(self.certificates) + len(self.weights_keys)

    def certificate(self, cert: x509.Certificate, common_name: str) -> dict | None:
        """The entry that revokes `cert` (by its sha256, or its common name), else None."""
        sha = cert_sha256(cert)
        if sha not in self._cert_sha and common_name not in self._cert_cn:
            return None
        return next(c for c in self.certificates if c["sha256"] == sha or c["common_name"] == common_name)

    def common_name_revoked(self, common_name: str) -> bool:
        return common_name in self._cert_cn

    def weights_key(self, public_key) -> dict | None:
        sha = key_sha256(public_key)
        if sha not in self._key_sha:
            return None
        return next(k for k in self.weights_keys if k["sha256"] == sha)

    # -- changing (the operator's side) --------------------------------------------------------
    def with_certificate(self, cert: x509.Certificate, name: str, common_name: str,
                         reason: str = "") -> "Revocations":
        if self.certificate(cert, common_name) is not None:
            return self
        entry = {"name": name, "common_name": common_name, "serial": f"{cert.serial_number:x}",
                 "sha256": cert_sha256(cert), "not_after": cert.not_valid_after_utc.isoformat(),
                 "revoked_at": _now(), "reason": reason}
        return Revocations.of(self.path, (*self.certificates, entry), self.weights_keys)

    def with_weights_key(self, public_key, key_id: str, reason: str = "") -> "Revocations":
        if self.weights_key(public_key) is not None:
            return self
        entry = {"key_id": key_id, "sha256": key_sha256(public_key), "revoked_at": _now(), "reason": reason}
        return Revocations.of(self.path, self.certificates, (*self.weights_keys, entry))

    def to_json(self) -> bytes:
        doc = {"format": FORMAT, "version": VERSION, "certificates": list(self.certificates),
               "weights_keys": list(self.weights_keys)}
        return (json.dumps(doc, indent=1, sort_keys=False) + "\n").encode()


def load(path: str) -> Revocations:
    """The list in `path` (a missing file: an empty list); RevocationError if it is not one."""
    try:
        with open(path, "rb") as fh:
            data = fh.read(MAX_BYTES + 1)
    except FileNotFoundError:
        return Revocations.of(path)
    except OSError as exc:
        raise RevocationError(f"{path}: cannot read: {exc.strerror or exc}") from None
    if len(data) > MAX_BYTES:
        raise RevocationError(f"{path}: larger than {MAX_BYTES} bytes; not a revocation list")
    try:
        doc = json.loads(data)
    except (ValueError, UnicodeDecodeError) as exc:
        raise RevocationError(f"{path}: not JSON ({exc})") from None
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise RevocationError(f"{path}: not a revocation list (expected \"format\": \"{FORMAT}\")")
    if doc.get("version") != VERSION:
        raise RevocationError(f"{path}: version {doc.get('version')!r}; this program reads version {VERSION} "
                              "(written by a newer selfdreamer-secure?)")
    certs = _entries(path, doc, "certificates", {"name": str, "common_name": str, "sha256": str})
    keys = _entries(path, doc, "weights_keys", {"key_id": str, "sha256": str})
    return Revocations.of(path, certs, keys)


def _entries(path: str, doc: dict, section: str, needed: dict) -> list[dict]:
    items = doc.get(section, [])
    if not isinstance(items, list):
        raise RevocationError(f"{path}: {section}: expected a list, got {type(items).__name__}")
    for i, item in enumerate(items):
        where = f"{path}: {section}[{i}]"
        if not isinstance(item, dict):
            raise RevocationError(f"{where}: expected an object, got {type(item).__name__}")
        for name, kind in needed.items():
            if not isinstance(item.get(name), kind) or not item[name]:
                raise RevocationError(f"{where}: needs {name!r} (a non-empty string)")
        if not _HEX64.fullmatch(item["sha256"]):
            raise RevocationError(f"{where}: sha256 {item['sha256'][:80]!r} is not 64 lower-case hex digits")
    return items


def save(revocations: Revocations, path: str | None = None) -> None:
    """Write the list (atomically, mode 0644): `path` holds the old list or the new one, never a mix."""
    path = path or revocations.path
    try:
        old = load(path)
    except RevocationError:
        old = Revocations.of(path)
    lost = (set(old._cert_sha) - set(revocations._cert_sha)) | (set(old._key_sha) - set(revocations._key_sha))
    if lost:
        raise RevocationError(f"{path}: refusing to drop {len(lost)} revoked entries (revocations are never undone)")
    try:
        atomic_write(path, revocations.to_json())
        os.chmod(path, 0o644)
    except OSError as exc:
        raise RevocationError(f"{path}: cannot write: {exc.strerror or exc}") from None


class Watch:
    """The list in `path`, re-read when the file changes (looked at most every `every_s` seconds).

    A list that cannot be read is reported as `error` and `current()` keeps the last good one; the
    callers decide (the edge's verifier then refuses everything: a revocation must not be lost)."""

    def __init__(self, path: str, every_s: float = 1.0):
        self.path, self.every_s = path, every_s
        self._state, self._checked = None, -1e9
        self._list, self.error = Revocations.of(path), ""

    def current(self) -> Revocations:
        now = time.monotonic()
        if now - self._checked >= self.every_s:
            self._checked = now
            try:
                st = os.stat(self.path)
                state = (st.st_size, st.st_mtime_ns, st.st_ino)
            except OSError:
                state = None
            if state != self._state:
                self._state = state
                try:
                    self._list, self.error = load(self.path), ""
                except RevocationError as exc:
                    self.error = str(exc)
        return self._list

    def weights_key_check(self, public_key):
        """A callable for protocol.signing.Verifier: why `public_key` may not be trusted now, or None."""
        def check() -> str | None:
            entry = self.current().weights_key(public_key)
            if entry is not None:
                return f"revoked on {entry.get('revoked_at', '')[:10] or '?'} ({self.path})"
            return f"the revocation list cannot be read: {self.error}" if self.error else None
        return check

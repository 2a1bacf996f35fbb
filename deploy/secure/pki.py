"""Keys, certificates and the bundle folders of `selfdreamer-secure` (cryptography only, no openssl).

    created = init_bundle("secrets", ["edge-1", "edge-2"], hosts=["cloud.lan", "10.0.0.5"])
    created = add_edge("secrets", "edge-3")
    changed = revoke("secrets", "edge-2")  # revoked.json everywhere; the bundle moved to secrets/revoked/
    changed = rotate_weights_key("secrets")
    report = inspect("secrets")            # rows for `show`

The layout (see `selfdreamer.common.identity` for what each process reads):

    DIR/ca.pem, DIR/ca.key                       the CA (the key never leaves the operator's machine)
    DIR/cloud/{ca,cert,key}.pem                  CN "cloud@<tag>": serverAuth + clientAuth, SAN = hosts
    DIR/cloud/weights-signing.pem                Ed25519 private key (PKCS8 PEM)
    DIR/cloud/weights-verify.pem                 Ed25519 public key (SubjectPublicKeyInfo PEM)
    DIR/cloud/edges/<id>.pem                     every edge's certificate: the cloud's list of edges
    DIR/cloud/readers/dashboard.pem              the dashboard's certificate
    DIR/cloud/revoked.json                       the revocation list (after the first revoke)
    DIR/edges/<id>/{ca,cert,key,weights-verify}.pem   CN "<id>@<tag>", clientAuth, SAN DNS:<id>
    DIR/dashboard/{ca,cert,key}.pem              CN "dashboard@<tag>", clientAuth: the read-only identity
    DIR/revoked/<id>-<tag>/                      a revoked edge's folder, moved out of the way

The tag is the low 64 bits of the certificate's serial number (random), so every certificate has
its own common name and the router's access control names exactly the pinned ones
(common/identity.py). `revoke` adds the certificates of an id to revoked.json, writes that file
into every identity folder and moves the id's folder aside, so that `add-edge` can issue it anew.

TLS keys are EC P-256 (ECDSA-SHA256 signatures, which zenoh's rustls accepts), stored as
unencrypted PKCS8 PEM. Every file is created exclusively and atomically (a temporary file with its
final mode, then os.link, which refuses an existing name): nothing is ever overwritten, and a
private key is never readable by others, not even for a moment. Every failure raises PkiError with
a one-line message that names the file.
"""
from __future__ import annotations

import datetime as dt
import errno
import glob
import hashlib
import ipaddress
import os
import re
import secrets
from dataclasses import dataclass, field

from cryptography import x509
from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec, ed25519
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from selfdreamer.common import revocation
from selfdreamer.common.identity import (MAX_NAME_LEN, IdentityError, issued_name, read_bytes, read_cert,
                                        read_private_key, read_public_key, split_name)
from selfdreamer.common.revocation import RevocationError, Revocations
from selfdreamer.protocol.errors import ProtocolError
from selfdreamer.protocol.keys import check_id

DEFAULT_DAYS = 365
MAX_DAYS = 36500
CA_NAME = "selfdreamer-ca"
CLOUD = "cloud"
DASHBOARD = "dashboard"
RESERVED = (CLOUD, DASHBOARD)
DEFAULT_HOSTS = ("localhost", "127.0.0.1")

CA_PEM, CA_KEY = "ca.pem", "ca.key"
CERT, KEY = "cert.pem", "key.pem"
SIGNING, VERIFY = "weights-signing.pem", "weights-verify.pem"

PRIVATE, PUBLIC, FOLDER = 0o600, 0o644, 0o700
_DNS_LABEL = re.compile(r"(?!-)[A-Za-z0-9-]{1,63}(?<!-)")


class PkiError(IdentityError):
    """Something the operator must fix; the message is one line naming the file or argument."""


# -- checks -----------------------------------------------------------------------------------

def check_edge_id(value: str) -> str:
    """The protocol id rule, plus the reserved names (any letter case)."""
    try:
        check_id("edge_id", value)
    except ProtocolError as exc:
        raise PkiError(str(exc)) from None
    if value.lower() in RESERVED:
        raise PkiError(f"edge_id: {value!r} is reserved (the names {', '.join(RESERVED)} are taken)")
    if len(value) > MAX_NAME_LEN:
        raise PkiError(f"edge_id: length {len(value)}: at most {MAX_NAME_LEN} characters fit in a certificate's "
                       f"common name beside its tag: {value[:20]!r}...")
    return value


def check_edge_ids(values) -> list[str]:
    ids = [check_edge_id(v) for v in values]
    if not ids:
        raise PkiError("--edges: give at least one edge id, e.g. --edges edge-1,edge-2")
    seen: dict[str, str] = {}
    for v in ids:
        if v.lower() in seen:
            raise PkiError(f"--edges: {v!r} given twice" if seen[v.lower()] == v
                           else f"--edges: {seen[v.lower()]!r} and {v!r} differ only in letter case")
        seen[v.lower()] = v
    return ids


def check_days(days: int) -> int:
    if not 1 <= days <= MAX_DAYS:
        raise PkiError(f"--days: expected 1..{MAX_DAYS}, got {days}")
    return days


def host_names(hosts) -> list[x509.GeneralName]:
    """--host values -> subjectAltName entries: an IP address as IP, anything else as DNS."""
    out: list[x509.GeneralName] = []
    for host in hosts or DEFAULT_HOSTS:
        host = host.strip()
        try:
            out.append(x509.IPAddress(ipaddress.ip_address(host.strip("[]"))))
            continue
        except ValueError:
            pass
        name = host[:-1] if host.endswith(".") else host
        labels = name.split(".")
        if labels and labels[0] == "*":          # a wildcard, for a whole subdomain
            labels = labels[1:]
        if not name or len(name) > 253 or not labels or not all(_DNS_LABEL.fullmatch(p) for p in labels):
            raise PkiError(f"--host: {host!r} is neither an IP address nor a DNS name "
                           "(letters, digits and '-', labels joined by '.')")
        out.append(x509.DNSName(name.lower()))
    if len(set(out)) != len(out):
        raise PkiError("--host: a name is given twice")
    return out


# -- files --------------------------------------------------------------------------------------

def write_new(path: str, data: bytes, mode: int) -> None:
    """Create `path` with `data`, atomically and exclusively, with `mode` from the start."""
    folder, base = os.path.split(path)
    tmp = os.path.join(folder, f".{base}.{secrets.token_hex(6)}.tmp")
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_CLOEXEC", 0) | getattr(os, "O_NOFOLLOW", 0)
    try:
        fd = os.open(tmp, flags, mode)
    except OSError as exc:
        raise PkiError(f"{path}: cannot create: {exc.strerror}") from None
    try:
        try:
            with os.fdopen(fd, "wb") as fh:
                fh.write(data)
                fh.flush()
                os.fsync(fh.fileno())
            os.link(tmp, path)                 # refuses an existing name, and never shows half a file
        except FileExistsError:
            raise PkiError(f"{path} exists; refusing to overwrite it") from None
        except OSError as exc:
            if exc.errno not in _NO_LINK:
                raise PkiError(f"{path}: cannot create: {exc.strerror}") from None
            _write_excl(path, data, flags, mode)     # a file system without hard links
    finally:
        try:
            os.unlink(tmp)
        except OSError:
            pass


_NO_LINK = {errno.EPERM, errno.EXDEV, errno.EMLINK, errno.ENOSYS, errno.EOPNOTSUPP}  # no hard links here


def _write_excl(path: str, data: bytes, flags: int, mode: int) -> None:
    try:
        fd = os.open(path, flags, mode)
    except FileExistsError:
        raise PkiError(f"{path} exists; refusing to overwrite it") from None
    except OSError as exc:
        raise PkiError(f"{path}: cannot create: {exc.strerror}") from None
    with os.fdopen(fd, "wb") as fh:
        fh.write(data)
        fh.flush()
        os.fsync(fh.fileno())


def make_folder(path: str, *, exist_ok: bool) -> None:
    try:
        os.mkdir(path, FOLDER)
    except FileExistsError:
        if not exist_ok:
            raise PkiError(f"{path} exists; refusing to reuse it") from None
        if not os.path.isdir(path):
            raise PkiError(f"{path} exists and is not a folder") from None
    except OSError as exc:
        raise PkiError(f"{path}: cannot create the folder: {exc.strerror}") from None


# -- keys and certificates -------------------------------------------------------------------------

def private_pem(key) -> bytes:
    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption())


def public_pem(pub) -> bytes:
    return pub.public_bytes(serialization.Encoding.PEM, serialization.PublicFormat.SubjectPublicKeyInfo)


def cert_pem(cert: x509.Certificate) -> bytes:
    return cert.public_bytes(serialization.Encoding.PEM)


def common_name(cert: x509.Certificate) -> str:
    names = cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)
    return str(names[0].value) if names else ""


def fingerprint(cert: x509.Certificate) -> str:
    """sha256 of the DER, first 16 hex characters."""
    return cert.fingerprint(hashes.SHA256()).hex()[:16]


def weights_key_id(pub: ed25519.Ed25519PublicKey) -> str:
    """First 8 hex characters of sha256 of the raw 32-byte Ed25519 public key."""
    raw = pub.public_bytes(serialization.Encoding.Raw, serialization.PublicFormat.Raw)
    return hashlib.sha256(raw).hexdigest()[:8]


def signed_by(cert: x509.Certificate, ca: x509.Certificate) -> bool:
    try:
        cert.verify_directly_issued_by(ca)
        return True
    except (ValueError, TypeError, InvalidSignature):
        return False


def _name(cn: str) -> x509.Name:
    return x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, cn)])


def _now() -> dt.datetime:
    return dt.datetime.now(dt.timezone.utc).replace(microsecond=0)


def make_ca(days: int, now: dt.datetime | None = None):
    """A self-signed CA: CA:TRUE pathlen 0, keyCertSign (and cRLSign)."""
    now = now or _now()
    key = ec.generate_private_key(ec.SECP256R1())
    pub = key.public_key()
    cert = (x509.CertificateBuilder()
            .subject_name(_name(CA_NAME)).issuer_name(_name(CA_NAME)).public_key(pub)
            .serial_number(x509.random_serial_number())
            .not_valid_before(now - dt.timedelta(hours=1)).not_valid_after(now + dt.timedelta(days=days))
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=False, content_commitment=False,
                                         key_encipherment=False, data_encipherment=False,
                                         key_agreement=False, key_cert_sign=True, crl_sign=True,
                                         encipher_only=False, decipher_only=False), critical=True)
            .add_extension(x509.SubjectKeyIdentifier.from_public_key(pub), critical=False)
            .sign(key, hashes.SHA256()))
    return key, cert


def issue(ca_key, ca_cert: x509.Certificate, name: str, *, san: list[x509.GeneralName],
          server: bool, days: int, now: dt.datetime | None = None):
    """A fresh P-256 key and its leaf certificate (clientAuth, plus serverAuth if `server`), with
    the common name `<name>@<tag>` of its serial number.

    The certificate never outlives the CA (a chain breaks when its CA expires anyway)."""
    now = now or _now()
    serial = x509.random_serial_number()
    cn = issued_name(name, serial)
    key = ec.generate_private_key(ec.SECP256R1())
    pub = key.public_key()
    not_after = min(now + dt.timedelta(days=days), ca_cert.not_valid_after_utc)
    usages = ([ExtendedKeyUsageOID.SERVER_AUTH] if server else []) + [ExtendedKeyUsageOID.CLIENT_AUTH]
    cert = (x509.CertificateBuilder()
            .subject_name(_name(cn)).issuer_name(ca_cert.subject).public_key(pub)
            .serial_number(serial)
            .not_valid_before(now - dt.timedelta(hours=1)).not_valid_after(not_after)
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=True, content_commitment=False,
                                         key_encipherment=False, data_encipherment=False,
                                         key_agreement=False, key_cert_sign=False, crl_sign=False,
                                         encipher_only=False, decipher_only=False), critical=True)
            .add_extension(x509.ExtendedKeyUsage(usages), critical=False)
            .add_extension(x509.SubjectAlternativeName(san), critical=False)
            .add_extension(x509.SubjectKeyIdentifier.from_public_key(pub), critical=False)
            .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()),
                           critical=False)
            .sign(ca_key, hashes.SHA256()))
    return key, cert


# -- the bundle --------------------------------------------------------------------------------------

def _edge_files(folder: str, edge: str) -> tuple[str, str]:
    return os.path.join(folder, "edges", edge), os.path.join(folder, CLOUD, "edges", f"{edge}.pem")


def _write_bundle(bundle: str, ca_pem: bytes, key, cert, verify_pem: bytes | None, created: list) -> None:
    for name, data, mode in ((CA_PEM, ca_pem, PUBLIC), (CERT, cert_pem(cert), PUBLIC),
                             (KEY, private_pem(key), PRIVATE), (VERIFY, verify_pem, PUBLIC)):
        if data is not None:
            path = os.path.join(bundle, name)
            write_new(path, data, mode)
            created.append(path)


def init_bundle(folder: str, edges, hosts=(), days: int = DEFAULT_DAYS,
                now: dt.datetime | None = None) -> list[str]:
    """Create the CA and every bundle in `folder` (which may exist, but must not hold a CA).

    Everything is checked before the first file is written. Returns the files created."""
    edges = check_edge_ids(edges)
    san = host_names(hosts)
    check_days(days)
    if os.path.lexists(folder) and not os.path.isdir(folder):
        raise PkiError(f"{folder} exists and is not a folder")
    ca_path = os.path.join(folder, CA_PEM)
    if os.path.lexists(ca_path):
        raise PkiError(f"{ca_path} exists; use add-edge to add edges")
    cloud, dash = os.path.join(folder, CLOUD), os.path.join(folder, DASHBOARD)
    planned = [os.path.join(folder, CA_KEY)]
    planned += [os.path.join(cloud, n) for n in (CA_PEM, CERT, KEY, SIGNING, VERIFY)]
    planned += [os.path.join(cloud, "readers", f"{DASHBOARD}.pem")]
    planned += [os.path.join(dash, n) for n in (CA_PEM, CERT, KEY)]
    for edge in edges:
        bundle, public = _edge_files(folder, edge)
        planned += [public] + [os.path.join(bundle, n) for n in (CA_PEM, CERT, KEY, VERIFY)]
    for path in planned:
        if os.path.lexists(path):
            raise PkiError(f"{path} exists; refusing to overwrite it (init needs a fresh folder)")

    now = now or _now()
    try:
        os.makedirs(folder, FOLDER, exist_ok=True)
    except OSError as exc:
        raise PkiError(f"{folder}: cannot create the folder: {exc.strerror}") from None
    for sub in (cloud, os.path.join(cloud, "edges"), os.path.join(cloud, "readers"),
                os.path.join(folder, "edges"), dash):
        make_folder(sub, exist_ok=True)
    created: list[str] = []
    ca_key, ca_cert = make_ca(days, now)
    ca_pem = cert_pem(ca_cert)
    write_new(os.path.join(folder, CA_KEY), private_pem(ca_key), PRIVATE)
    created.append(os.path.join(folder, CA_KEY))
    write_new(ca_path, ca_pem, PUBLIC)
    created.append(ca_path)

    signing = ed25519.Ed25519PrivateKey.generate()
    verify_pem = public_pem(signing.public_key())
    key, cert = issue(ca_key, ca_cert, CLOUD, san=san, server=True, days=days, now=now)
    _write_bundle(cloud, ca_pem, key, cert, verify_pem, created)
    write_new(os.path.join(cloud, SIGNING), private_pem(signing), PRIVATE)
    created.append(os.path.join(cloud, SIGNING))

    key, cert = issue(ca_key, ca_cert, DASHBOARD, san=[x509.DNSName(DASHBOARD)], server=False,
                      days=days, now=now)
    _write_bundle(dash, ca_pem, key, cert, None, created)
    readers = os.path.join(cloud, "readers", f"{DASHBOARD}.pem")
    write_new(readers, cert_pem(cert), PUBLIC)
    created.append(readers)

    for edge in edges:
        created += _issue_edge(folder, edge, ca_key, ca_cert, ca_pem, verify_pem, days, now)
    return created


def _issue_edge(folder, edge, ca_key, ca_cert, ca_pem, verify_pem, days, now) -> list[str]:
    bundle, public = _edge_files(folder, edge)
    make_folder(bundle, exist_ok=False)
    created: list[str] = []
    key, cert = issue(ca_key, ca_cert, edge, san=[x509.DNSName(edge)], server=False, days=days, now=now)
    _write_bundle(bundle, ca_pem, key, cert, verify_pem, created)
    write_new(public, cert_pem(cert), PUBLIC)
    created.append(public)
    return created


def add_edge(folder: str, edge: str, days: int = DEFAULT_DAYS,
             now: dt.datetime | None = None) -> list[str]:
    """Issue one more edge with the CA of `folder`: DIR/edges/<id>/ and DIR/cloud/edges/<id>.pem."""
    check_edge_id(edge)
    check_days(days)
    if not os.path.isdir(folder):
        raise PkiError(f"{folder}: no such folder (run init first)")
    bundle, public = _edge_files(folder, edge)
    for path in (bundle, public):
        if os.path.lexists(path):
            raise PkiError(f"{path} exists; edge {edge!r} is already in the bundle (to replace its "
                           f"certificate: selfdreamer-secure revoke {folder} {edge}, then add-edge)")
    ca_path, key_path = os.path.join(folder, CA_PEM), os.path.join(folder, CA_KEY)
    ca_pem = read_bytes(ca_path, " (add-edge needs the CA that init made)")
    ca_cert = read_cert(ca_path)
    read_bytes(key_path, " (add-edge needs the CA's private key that init made)")
    ca_key = read_private_key(key_path)
    if public_pem(ca_key.public_key()) != public_pem(ca_cert.public_key()):
        raise PkiError(f"{key_path}: does not match {ca_path}")
    now = now or _now()
    if ca_cert.not_valid_after_utc <= now:
        raise PkiError(f"{ca_path}: the CA expired on {ca_cert.not_valid_after_utc.date().isoformat()}; "
                       "make a new bundle with init")
    verify_path = os.path.join(folder, CLOUD, VERIFY)
    verify = read_public_key(verify_path)
    if not isinstance(verify, ed25519.Ed25519PublicKey):
        raise PkiError(f"{verify_path}: not an Ed25519 public key")
    if not os.path.isdir(os.path.join(folder, CLOUD)):
        raise PkiError(f"{os.path.join(folder, CLOUD)}: no such folder")
    revoked = _read_list(folder)
    if revoked.weights_key(verify) is not None:
        raise PkiError(f"{verify_path}: the weights key is revoked; finish its replacement first "
                       f"(selfdreamer-secure revoke {folder} --weights-key)")
    make_folder(os.path.join(folder, CLOUD, "edges"), exist_ok=True)
    make_folder(os.path.join(folder, "edges"), exist_ok=True)
    created = _issue_edge(folder, edge, ca_key, ca_cert, ca_pem, public_pem(verify), days, now)
    if len(revoked):                       # the new robot knows what is revoked, as the others do
        bundle_list = os.path.join(bundle, revocation.FILE)
        _save(revoked, bundle_list)
        created.append(bundle_list)
    return created


# -- revoke ----------------------------------------------------------------------------------------------

def list_path(folder: str) -> str:
    """The operator's copy of the revocation list: DIR/cloud/revoked.json."""
    return os.path.join(folder, CLOUD, revocation.FILE)


def _read_list(folder: str) -> Revocations:
    try:
        return revocation.load(list_path(folder))
    except RevocationError as exc:
        raise PkiError(str(exc)) from None


def _save(revoked: Revocations, path: str) -> None:
    try:
        revocation.save(revoked, path)
    except RevocationError as exc:
        raise PkiError(str(exc)) from None


def _identity_folders(folder: str) -> list[str]:
    """Every identity folder of the bundle but the cloud's: where copies of the list go."""
    out = sorted(os.path.dirname(p) for p in glob.glob(os.path.join(glob.escape(folder), "edges", "*", CERT)))
    if os.path.isfile(os.path.join(folder, DASHBOARD, CERT)):
        out.append(os.path.join(folder, DASHBOARD))
    return out


def _publish(folder: str, revoked: Revocations) -> list[str]:
    """The list into DIR/cloud first (what the cloud and routers apply), then every other folder."""
    written = [list_path(folder)]
    _save(revoked, written[0])
    for bundle in _identity_folders(folder):
        path = os.path.join(bundle, revocation.FILE)
        _save(revoked, path)
        written.append(path)
    return written


def revoke(folder: str, edge: str, reason: str = "") -> tuple[list[dict], list[str]]:
    """Revoke every certificate the bundle holds for `edge` (the cloud's pinned copy and the edge's
    own, if they differ); -> (the new entries, the files written or moved).

    The list is written (DIR/cloud/revoked.json, then a copy in every identity folder) before
    anything is moved: DIR/edges/<id>/ goes to DIR/revoked/<id>-<tag>/ and DIR/cloud/edges/<id>.pem
    is removed (its entry in the list keeps its fingerprint), so `add-edge` can issue the id anew."""
    if edge.lower() in RESERVED:
        raise PkiError(f"revoke: {edge!r} is not an edge; only edge identities can be revoked (the cloud's and "
                       "the dashboard's certificates are replaced by making a new bundle with init)")
    try:
        check_id("edge_id", edge)
    except ProtocolError as exc:
        raise PkiError(str(exc)) from None
    if not os.path.isdir(folder):
        raise PkiError(f"{folder}: no such folder")
    ca_path = os.path.join(folder, CA_PEM)
    ca = read_cert(ca_path)
    bundle, public = _edge_files(folder, edge)
    certs = []
    for path in (public, os.path.join(bundle, CERT)):
        if not os.path.isfile(path):
            continue
        cert = read_cert(path)
        name = split_name(common_name(cert))[0]
        if name != edge:
            raise PkiError(f"{path}: its certificate is {common_name(cert)!r}, not one of {edge!r}")
        if not signed_by(cert, ca):
            raise PkiError(f"{path}: not signed by {ca_path}")
        if all(cert_pem(cert) != cert_pem(c) for _, c in certs):
            certs.append((path, cert))
    if not certs:
        raise PkiError(f"revoke: no certificate of {edge!r} in {public} or {bundle} (nothing to revoke)")
    old = _read_list(folder)
    revoked = old
    for _, cert in certs:
        revoked = revoked.with_certificate(cert, edge, common_name(cert), reason)
    changed = _publish(folder, revoked)
    aside = os.path.join(folder, "revoked")
    if os.path.isdir(bundle):
        make_folder(aside, exist_ok=True)
        tag = split_name(common_name(certs[-1][1]))[1] or fingerprint(certs[-1][1])
        target = os.path.join(aside, f"{edge}-{tag}")
        if os.path.lexists(target):
            raise PkiError(f"{target} exists; move it away and run revoke again (the list is written already)")
        os.rename(bundle, target)
        changed.append(target)
    if os.path.lexists(public):
        os.unlink(public)
        changed.append(public)
    entries = [e for e in revoked.certificates if e not in old.certificates]
    return entries, changed


def rotate_weights_key(folder: str, reason: str = "") -> tuple[str, str, list[str]]:
    """Revoke the weights signing key and make a new pair; -> (old key id, new key id, files written).

    Order: the list (with the old key) first, then the new public key into DIR/cloud and every
    edge folder, then the new private key. Run it again after an interruption: a key that is
    revoked already is simply replaced."""
    cloud = os.path.join(folder, CLOUD)
    verify_path, signing_path = os.path.join(cloud, VERIFY), os.path.join(cloud, SIGNING)
    verify = read_public_key(verify_path)
    if not isinstance(verify, ed25519.Ed25519PublicKey):
        raise PkiError(f"{verify_path}: not an Ed25519 public key")
    old_id = weights_key_id(verify)
    revoked = _read_list(folder).with_weights_key(verify, old_id, reason)
    changed = _publish(folder, revoked)
    signing = ed25519.Ed25519PrivateKey.generate()
    new_pem = public_pem(signing.public_key())
    for bundle in [cloud] + [b for b in _identity_folders(folder) if os.path.basename(b) != DASHBOARD]:
        path = os.path.join(bundle, VERIFY)
        _replace(path, new_pem, PUBLIC)
        changed.append(path)
    _replace(signing_path, private_pem(signing), PRIVATE)
    changed.append(signing_path)
    return old_id, weights_key_id(signing.public_key()), changed


def _replace(path: str, data: bytes, mode: int) -> None:
    """`path` holds the old bytes or the new ones (a temporary file with `mode`, renamed over it)."""
    tmp = f"{path}.{secrets.token_hex(6)}.tmp"
    write_new(tmp, data, mode)
    try:
        os.replace(tmp, path)
    except OSError as exc:
        os.unlink(tmp)
        raise PkiError(f"{path}: cannot replace: {exc.strerror}") from None


# -- show ----------------------------------------------------------------------------------------------

@dataclass
class Row:
    role: str                 # ca, cloud, edge, reader
    name: str                 # the name in the certificate's CN (the part before "@<tag>")
    not_after: dt.datetime
    days_left: int
    fingerprint: str
    path: str
    notes: list[str] = field(default_factory=list)


@dataclass
class Report:
    rows: list[Row]
    weights_key_id: str
    weights_path: str
    revoked: Revocations = field(default_factory=Revocations)

    def problems(self) -> int:
        return sum(1 for r in self.rows if r.notes)


def days_left(not_after: dt.datetime, now: dt.datetime) -> int:
    """Whole days to `not_after`, rounded to the nearest (negative once expired)."""
    return round((not_after - now).total_seconds() / 86400)


def _row(role: str, path: str, ca: x509.Certificate | None, now: dt.datetime,
         ca_copy: str | None = None, ca_pem: bytes | None = None,
         revoked: Revocations | None = None) -> Row:
    cert = read_cert(path)
    end = cert.not_valid_after_utc
    cn = common_name(cert)
    row = Row(role, split_name(cn)[0] if role != "ca" else cn, end, days_left(end, now), fingerprint(cert), path)
    if revoked is not None and revoked.certificate(cert, cn) is not None:
        row.notes.append("REVOKED")
    if end <= now:
        row.notes.append("EXPIRED")
    elif cert.not_valid_before_utc > now:
        row.notes.append("not valid yet")
    if ca is not None and not signed_by(cert, ca):
        row.notes.append("NOT signed by ca.pem")
    if ca_copy is not None and ca_pem is not None:
        if not os.path.exists(ca_copy):
            row.notes.append(f"{os.path.basename(ca_copy)} missing")
        elif read_bytes(ca_copy) != ca_pem:
            row.notes.append(f"{os.path.basename(ca_copy)} differs from the CA")
    return row


def inspect(folder: str, now: dt.datetime | None = None) -> Report:
    """Every certificate of the bundle, with what is wrong with it (expired, missing on one side...)."""
    if not os.path.isdir(folder):
        raise PkiError(f"{folder}: no such folder")
    now = now or dt.datetime.now(dt.timezone.utc)
    ca_path = os.path.join(folder, CA_PEM)
    ca_pem = read_bytes(ca_path)
    ca = read_cert(ca_path)
    revoked = _read_list(folder)
    rows = [_row("ca", ca_path, None, now)]
    if not signed_by(ca, ca):
        rows[0].notes.append("not self-signed")
    cloud = os.path.join(folder, CLOUD)
    cloud_cert = os.path.join(cloud, CERT)
    if os.path.exists(cloud_cert):
        rows.append(_row("cloud", cloud_cert, ca, now, os.path.join(cloud, CA_PEM), ca_pem, revoked))
        if rows[-1].name != CLOUD:
            rows[-1].notes.append(f"CN should be {CLOUD!r}")

    verify_path = os.path.join(cloud, VERIFY)
    key_id, cloud_verify = "", None
    if os.path.exists(verify_path):
        pub = read_public_key(verify_path)
        if not isinstance(pub, ed25519.Ed25519PublicKey):
            raise PkiError(f"{verify_path}: not an Ed25519 public key")
        key_id, cloud_verify = weights_key_id(pub), public_pem(pub)
        if revoked.weights_key(pub) is not None:
            key_id += " (REVOKED: finish with revoke --weights-key)"

    def pair(role, bundles: dict[str, str], copies: dict[str, str], where: str):
        for name in sorted(set(bundles) | set(copies)):
            if name in bundles:
                bundle = os.path.dirname(bundles[name])
                row = _row(role, bundles[name], ca, now, os.path.join(bundle, CA_PEM), ca_pem, revoked)
                if name not in copies:
                    row.notes.append(f"not in {where} (the cloud will refuse it)")
                elif read_bytes(copies[name]) != read_bytes(bundles[name]):
                    row.notes.append(f"{copies[name]} is a different certificate")
                if role == "edge":
                    verify = os.path.join(bundle, VERIFY)
                    if not os.path.exists(verify):
                        row.notes.append(f"{VERIFY} missing")
                    elif cloud_verify is not None and public_pem(read_public_key(verify)) != cloud_verify:
                        row.notes.append(f"{VERIFY} differs from the cloud's")
            else:
                row = _row(role, copies[name], ca, now, revoked=revoked)
                row.notes.append("only in the cloud's list (no bundle folder)")
            if row.name != name:
                row.notes.append(f"CN {row.name!r} does not match the file name")
            rows.append(row)

    bundles = {os.path.basename(os.path.dirname(p)): p
               for p in glob.glob(os.path.join(glob.escape(folder), "edges", "*", CERT))}
    copies = {os.path.basename(p)[:-4]: p for p in glob.glob(os.path.join(glob.escape(cloud), "edges", "*.pem"))}
    pair("edge", bundles, copies, os.path.join(cloud, "edges"))
    dash_cert = os.path.join(folder, DASHBOARD, CERT)
    bundles = {DASHBOARD: dash_cert} if os.path.exists(dash_cert) else {}
    copies = {os.path.basename(p)[:-4]: p for p in glob.glob(os.path.join(glob.escape(cloud), "readers", "*.pem"))}
    pair("reader", bundles, copies, os.path.join(cloud, "readers"))
    return Report(rows, key_id, verify_path if key_id else "", revoked)

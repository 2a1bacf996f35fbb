"""Reading one identity folder that `selfdreamer-secure init` / `add-edge` made.

`selfdreamer-secure init DIR --edges edge-1,edge-2` writes a CA and one folder per machine:

    DIR/ca.pem, DIR/ca.key             the CA; ca.key stays on the operator's machine
    DIR/cloud/                         the cloud (router + learner), CN "cloud@<tag>"
        ca.pem cert.pem key.pem        TLS (EC P-256): serverAuth + clientAuth, SAN = the --host names
        weights-signing.pem            Ed25519 private key (PKCS8 PEM): signs the policy weights
        weights-verify.pem             its public key (SubjectPublicKeyInfo PEM)
        edges/<id>.pem                 each edge's certificate: the edges the cloud admits (pinned)
        readers/dashboard.pem          each read-only identity's certificate
        revoked.json                   the revocation list, once something was revoked (common/revocation.py)
    DIR/edges/<id>/                    one robot, CN "<id>@<tag>" (the protocol's id rule), clientAuth
        ca.pem cert.pem key.pem weights-verify.pem [revoked.json]
    DIR/dashboard/                     the read-only identity, CN "dashboard@<tag>", clientAuth
        ca.pem cert.pem key.pem [revoked.json]

Common names. Every certificate's common name is `<name>@<tag>`, the tag being the low 64 bits
of its serial number in hex, so a common name names one issuance: Zenoh's access control matches
the common name only, and with the tag a re-issued identity (same name, new certificate) and the
old certificate are two different subjects. The name (edge id, "cloud", "dashboard") is the part
before "@". Certificates made before tags (CN = the bare name) still work, but the router cannot
tell two of them apart; the cloud warns about them (re-issue with `revoke` + `add-edge`).

`load_identity(folder)` reads one of the machine folders (DIR/cloud, DIR/edges/<id> or
DIR/dashboard) and checks it before a process opens anything: every needed file is there and
readable, cert.pem parses, the CA in ca.pem signed it, it has not expired nor been revoked,
key.pem is its private key, and the role's extra files are there. The role comes from the name:
"cloud" -> "cloud", "dashboard" -> "reader", anything else -> "edge" (the name is then the edge id).
For the cloud, `edges` and `readers` are the names of the certificates in cloud/edges/ and
cloud/readers/ that are not revoked (each must be signed by the CA and named <name>.pem), and
`admitted` their exact common names: what the router's access control admits.
`load_identity(folder, signing=False)` is the router's: the cloud's TLS identity and the lists,
never the weights keys (a stand-alone router's folder need not hold them).

Every failure raises IdentityError, one line naming the file and what is wrong. A private key that
group or others can read only logs a warning.

    ident = load_identity("/etc/selfdreamer/cloud")
    SessionSpec(..., tls_root_ca=ident.ca, tls_certificate=ident.cert, tls_private_key=ident.key,
                tls_mtls=True)
"""
from __future__ import annotations

import glob
import logging
import os
import stat
import time
from dataclasses import dataclass

from cryptography import x509
from cryptography.exceptions import InvalidSignature, UnsupportedAlgorithm
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric import ed25519
from cryptography.x509.oid import NameOID

from selfdreamer.protocol.errors import ProtocolError
from selfdreamer.protocol.keys import check_id

from . import revocation
from .revocation import RevocationError, Revocations

log = logging.getLogger(__name__)

CA, CERT, KEY = "ca.pem", "cert.pem", "key.pem"
SIGNING, VERIFY = "weights-signing.pem", "weights-verify.pem"
REVOKED = revocation.FILE
CLOUD_CN, READER_CN = "cloud", "dashboard"
ROLES = ("cloud", "edge", "reader")
TAG_SEP = "@"                  # not in the id alphabet, so `<name>@<tag>` splits one way only
TAG_BITS = 64
MAX_NAME_LEN = 64 - 1 - TAG_BITS // 4    # X.509 caps a common name at 64 characters


class IdentityError(ValueError):
    """An identity folder cannot be used; the message names the folder or file and the problem."""


@dataclass(frozen=True)
class Identity:
    role: str              # "cloud", "edge" or "reader"
    name: str              # the name in the certificate's common name (the edge id for an edge)
    folder: str
    ca: str                # paths
    cert: str
    key: str
    signing_key: str = ""  # cloud only: weights-signing.pem
    verify_key: str = ""   # cloud and edge: weights-verify.pem
    edges: tuple[str, ...] = ()    # cloud only: names of the admitted cloud/edges/*.pem, sorted
    readers: tuple[str, ...] = ()  # cloud only: names of the admitted cloud/readers/*.pem, sorted
    not_after: float = 0.0         # UNIX time the certificate expires
    common_name: str = ""          # the certificate's whole common name, `<name>@<tag>` (or the bare name)
    revocations: str = ""          # path of the folder's revoked.json (it may not exist)
    # cloud only: (role, name, common name) of every admitted certificate: the router's subjects
    admitted: tuple[tuple[str, str, str], ...] = ()


# -- names -----------------------------------------------------------------------------------------

def issued_name(name: str, serial: int) -> str:
    """The common name of a certificate for `name` with this serial number: `<name>@<tag>`."""
    return f"{name}{TAG_SEP}{serial & ((1 << TAG_BITS) - 1):0{TAG_BITS // 4}x}"


def split_name(common_name: str) -> tuple[str, str]:
    """`edge-2@5f0c1d2e3a4b5c6d` -> ("edge-2", "5f0c1d2e3a4b5c6d"); a bare name -> (name, "")."""
    name, _, tag = common_name.partition(TAG_SEP)
    return name, tag


def check_tag(path: str, cert: x509.Certificate, common_name: str) -> None:
    """A tagged common name must carry its own serial's tag (anything else is not what we issued)."""
    name, tag = split_name(common_name)
    if tag and issued_name(name, cert.serial_number) != common_name:
        raise IdentityError(f"{path}: common name {common_name!r} does not carry the certificate's serial "
                            f"(expected {issued_name(name, cert.serial_number)!r})")


# -- reading ---------------------------------------------------------------------------------------

def read_bytes(path: str, what: str = "") -> bytes:
    """The file's bytes; IdentityError naming it (and `what` it is for) if it cannot be read."""
    try:
        with open(path, "rb") as fh:
            return fh.read()
    except FileNotFoundError:
        raise IdentityError(f"{path}: missing{what}") from None
    except IsADirectoryError:
        raise IdentityError(f"{path}: is a folder, expected a file") from None
    except OSError as exc:
        raise IdentityError(f"{path}: cannot read: {exc.strerror or exc}") from None


def read_cert(path: str) -> x509.Certificate:
    data = read_bytes(path)
    try:
        return x509.load_pem_x509_certificate(data)
    except ValueError:
        raise IdentityError(f"{path}: not a PEM certificate") from None


def read_private_key(path: str, warn_open: bool = True):
    data = read_bytes(path)
    try:
        key = serialization.load_pem_private_key(data, password=None)
    except TypeError:
        raise IdentityError(f"{path}: the key is encrypted; an unencrypted PEM key is needed") from None
    except (ValueError, UnsupportedAlgorithm):
        raise IdentityError(f"{path}: not a PEM private key") from None
    if warn_open:
        _warn_if_open(path)
    return key


def read_public_key(path: str):
    data = read_bytes(path)
    try:
        return serialization.load_pem_public_key(data)
    except (ValueError, UnsupportedAlgorithm):
        raise IdentityError(f"{path}: not a PEM public key") from None


def read_revocations(folder: str) -> Revocations:
    """folder/revoked.json (empty when there is none); IdentityError if it is not a revocation list."""
    try:
        return revocation.load(os.path.join(folder, REVOKED))
    except RevocationError as exc:
        raise IdentityError(str(exc)) from None


def _warn_if_open(path: str) -> None:
    try:
        mode = os.stat(path).st_mode
    except OSError:
        return
    if mode & (stat.S_IRWXG | stat.S_IRWXO):
        log.warning("%s: private key readable by group or others (mode %03o); chmod 600 it",
                    path, stat.S_IMODE(mode))


def _spki(pub) -> bytes:
    return pub.public_bytes(serialization.Encoding.DER, serialization.PublicFormat.SubjectPublicKeyInfo)


def common_name(cert: x509.Certificate) -> str:
    names = cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)
    return str(names[0].value) if names else ""


def _check_signed(path: str, cert: x509.Certificate, ca_path: str, ca: x509.Certificate) -> None:
    try:
        cert.verify_directly_issued_by(ca)       # issuer name == CA subject, and the CA's signature
    except (ValueError, TypeError, InvalidSignature):
        raise IdentityError(f"{path}: not signed by the CA in {ca_path}") from None


def _role(name: str) -> str:
    return {CLOUD_CN: "cloud", READER_CN: "reader"}.get(name, "edge")


def _revoked_line(path: str, entry: dict, revoked: Revocations) -> str:
    when = entry.get("revoked_at", "")[:10] or "?"
    return f"{path}: revoked on {when} ({revoked.path})"


@dataclass(frozen=True)
class Listed:
    """What the cloud's list (edges/ or readers/) holds: who is admitted, who was left out and why."""
    admitted: tuple[tuple[str, str], ...]   # (name, common name), sorted by name
    revoked: tuple[str, ...]                # names whose pinned certificate is revoked
    untagged: tuple[str, ...]               # names whose certificate predates tags


def list_certificates(folder: str, ca_path: str, ca: x509.Certificate, revoked: Revocations, *,
                      field: str, reserved: tuple[str, ...], now: float) -> Listed:
    """folder/*.pem: each signed by the CA, named <name>.pem; revoked ones are left out."""
    admitted, gone, untagged = [], [], []
    for path in sorted(glob.glob(os.path.join(glob.escape(folder), "*.pem"))):
        cert = read_cert(path)
        cn = common_name(cert)
        name, tag = split_name(cn)
        stem = os.path.basename(path)[:-len(".pem")]
        if name != stem:
            raise IdentityError(f"{path}: the certificate's common name is {cn!r}, the file name says {stem!r}")
        try:
            check_id(field, name)
        except ProtocolError as exc:
            raise IdentityError(f"{path}: common name: {exc}") from None
        if name in reserved:
            raise IdentityError(f"{path}: the name {name!r} is reserved; it cannot be in {folder}")
        _check_signed(path, cert, ca_path, ca)
        check_tag(path, cert, cn)
        entry = revoked.certificate(cert, cn)
        if entry is not None:
            log.warning("%s; %r is not admitted", _revoked_line(path, entry, revoked), name)
            gone.append(name)
            continue
        if cert.not_valid_after_utc.timestamp() <= now:
            log.warning("%s: the certificate of %r expired on %s; it cannot connect", path, name,
                        cert.not_valid_after_utc.date().isoformat())
        if not tag:
            untagged.append(name)
        admitted.append((name, cn))
    return Listed(tuple(admitted), tuple(gone), tuple(untagged))


def _own_certificate(folder: str, now: float, revoked: Revocations):
    """ca.pem, cert.pem and key.pem of `folder`, checked; -> (paths, ca, cert, common name)."""
    ca_path, cert_path, key_path = (os.path.join(folder, n) for n in (CA, CERT, KEY))
    ca = read_cert(ca_path)
    cert = read_cert(cert_path)
    key = read_private_key(key_path)
    _check_signed(cert_path, cert, ca_path, ca)
    if cert.not_valid_after_utc.timestamp() <= now:
        raise IdentityError(f"{cert_path}: expired on {cert.not_valid_after_utc.isoformat()} "
                            "(issue a new one with selfdreamer-secure)")
    if cert.not_valid_before_utc.timestamp() > now:
        raise IdentityError(f"{cert_path}: not valid before {cert.not_valid_before_utc.isoformat()} "
                            "(is this machine's clock right?)")
    if _spki(key.public_key()) != _spki(cert.public_key()):
        raise IdentityError(f"{key_path}: not the private key of {cert_path}")
    cn = common_name(cert)
    if not cn:
        raise IdentityError(f"{cert_path}: the certificate has no common name")
    check_tag(cert_path, cert, cn)
    entry = revoked.certificate(cert, cn)
    if entry is not None:
        raise IdentityError(f"{_revoked_line(cert_path, entry, revoked)}; this identity can no longer "
                            "connect: ask the operator for a new one (selfdreamer-secure add-edge)")
    return (ca_path, cert_path, key_path), ca, cert, cn


def _verify_key(folder: str, revoked: Revocations) -> tuple[str, ed25519.Ed25519PublicKey]:
    path = os.path.join(folder, VERIFY)
    verify = read_public_key(path)
    if not isinstance(verify, ed25519.Ed25519PublicKey):
        raise IdentityError(f"{path}: not an Ed25519 public key")
    entry = revoked.weights_key(verify)
    if entry is not None:
        raise IdentityError(f"{path}: the weights key {entry['key_id']} was revoked on "
                            f"{entry.get('revoked_at', '')[:10] or '?'} ({revoked.path}); copy the new "
                            "weights-verify.pem (and weights-signing.pem for the cloud) from the operator's DIR")
    return path, verify


def load_identity(folder: str, signing: bool = True) -> Identity:
    """Read and check one identity folder (DIR/cloud, DIR/edges/<id> or DIR/dashboard).

    `signing=False`: a cloud folder as a router reads it (no weights keys are read or needed)."""
    folder = os.path.abspath(folder)
    if not os.path.isdir(folder):
        raise IdentityError(f"identity folder {folder}: no such folder (make one with `selfdreamer-secure init`)"
                            if not os.path.exists(folder) else f"identity folder {folder}: not a folder")
    now = time.time()
    revoked = read_revocations(folder)
    (ca_path, cert_path, key_path), ca, cert, cn = _own_certificate(folder, now, revoked)
    name = split_name(cn)[0]
    role = _role(name)
    base = dict(role=role, name=name, folder=folder, ca=ca_path, cert=cert_path, key=key_path,
                not_after=cert.not_valid_after_utc.timestamp(), common_name=cn, revocations=revoked.path)
    if role == "reader":
        return Identity(**base)
    if role == "edge":
        try:
            check_id("edge_id", name)
        except ProtocolError as exc:
            raise IdentityError(f"{cert_path}: common name: {exc}") from None
        verify_path, _ = _verify_key(folder, revoked)
        return Identity(**base, verify_key=verify_path)

    keys = {}
    if signing:
        verify_path, verify = _verify_key(folder, revoked)
        signing_path = os.path.join(folder, SIGNING)
        key = read_private_key(signing_path)
        if not isinstance(key, ed25519.Ed25519PrivateKey):
            raise IdentityError(f"{signing_path}: not an Ed25519 private key")
        if _spki(key.public_key()) != _spki(verify):
            raise IdentityError(f"{signing_path}: does not match {verify_path}")
        keys = dict(signing_key=signing_path, verify_key=verify_path)
    edges, readers = admitted_lists(folder, ca_path, ca, revoked, now)
    return Identity(**base, **keys, edges=tuple(n for n, _ in edges.admitted),
                    readers=tuple(n for n, _ in readers.admitted),
                    admitted=tuple([("edge", n, c) for n, c in edges.admitted]
                                   + [("reader", n, c) for n, c in readers.admitted]))


def admitted_lists(folder: str, ca_path: str, ca: x509.Certificate, revoked: Revocations,
                   now: float) -> tuple[Listed, Listed]:
    """The cloud folder's edges/ and readers/, revocations applied."""
    edges = list_certificates(os.path.join(folder, "edges"), ca_path, ca, revoked, field="edge_id",
                              reserved=(CLOUD_CN, READER_CN), now=now)
    readers = list_certificates(os.path.join(folder, "readers"), ca_path, ca, revoked, field="reader",
                                reserved=(CLOUD_CN,), now=now)
    overlap = {n for n, _ in edges.admitted} & {n for n, _ in readers.admitted}
    if overlap:
        raise IdentityError(f"{folder}: {sorted(overlap)[0]!r} is both in edges/ and in readers/")
    if edges.untagged or readers.untagged:
        names = ", ".join((*edges.untagged, *readers.untagged))
        log.warning("%s: the certificates of %s predate per-certificate names: the router admits any "
                    "certificate of the CA with that bare name, so a revoked or re-issued one of them "
                    "could still connect; re-issue each with `selfdreamer-secure revoke DIR ID` and "
                    "`selfdreamer-secure add-edge DIR ID`", folder, names)
    return edges, readers

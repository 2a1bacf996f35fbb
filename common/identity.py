"""Reading one identity folder that `selfdreamer-secure init` / `add-edge` made.

`selfdreamer-secure init DIR --edges edge-1,edge-2` writes a CA and one folder per machine:

    DIR/ca.pem, DIR/ca.key             the CA; ca.key stays on the operator's machine
    DIR/cloud/                         the cloud (router + learner), CN "cloud"
        ca.pem cert.pem key.pem        TLS (EC P-256): serverAuth + clientAuth, SAN = the --host names
        weights-signing.pem            Ed25519 private key (PKCS8 PEM): signs the policy weights
        weights-verify.pem             its public key (SubjectPublicKeyInfo PEM)
        edges/<id>.pem                 each edge's certificate: the edges the cloud admits
        readers/dashboard.pem          each read-only identity's certificate
    DIR/edges/<id>/                    one robot, CN <id> (the protocol's id rule), clientAuth
        ca.pem cert.pem key.pem weights-verify.pem
    DIR/dashboard/                     the read-only identity, CN "dashboard", clientAuth
        ca.pem cert.pem key.pem

`load_identity(folder)` reads one of the machine folders (DIR/cloud, DIR/edges/<id> or
DIR/dashboard) and checks it before a process opens anything: every needed file is there and
readable, cert.pem parses, the CA in ca.pem signed it, it has not expired, key.pem is its private
key, and the role's extra files are there. The role comes from the certificate's common name:
"cloud" -> "cloud", "dashboard" -> "reader", anything else -> "edge" (the CN is then the edge id).
For the cloud, `edges` and `readers` are the CNs of the certificates in cloud/edges/ and
cloud/readers/ (each must be signed by the CA and named <CN>.pem).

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

log = logging.getLogger(__name__)

CA, CERT, KEY = "ca.pem", "cert.pem", "key.pem"
SIGNING, VERIFY = "weights-signing.pem", "weights-verify.pem"
CLOUD_CN, READER_CN = "cloud", "dashboard"
ROLES = ("cloud", "edge", "reader")


class IdentityError(ValueError):
    """An identity folder cannot be used; the message names the folder or file and the problem."""


@dataclass(frozen=True)
class Identity:
    role: str              # "cloud", "edge" or "reader"
    name: str              # the certificate's common name (the edge id for an edge)
    folder: str
    ca: str                # paths
    cert: str
    key: str
    signing_key: str = ""  # cloud only: weights-signing.pem
    verify_key: str = ""   # cloud and edge: weights-verify.pem
    edges: tuple[str, ...] = ()    # cloud only: CNs of cloud/edges/*.pem, sorted
    readers: tuple[str, ...] = ()  # cloud only: CNs of cloud/readers/*.pem, sorted
    not_after: float = 0.0         # UNIX time the certificate expires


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


def _role(cn: str) -> str:
    return {CLOUD_CN: "cloud", READER_CN: "reader"}.get(cn, "edge")


def _listed(folder: str, ca_path: str, ca: x509.Certificate, *, field: str, reserved: tuple[str, ...],
            now: float) -> tuple[str, ...]:
    """CNs of folder/*.pem; each certificate signed by the CA and named <CN>.pem."""
    names = []
    for path in sorted(glob.glob(os.path.join(glob.escape(folder), "*.pem"))):
        cert = read_cert(path)
        cn = common_name(cert)
        stem = os.path.basename(path)[:-len(".pem")]
        if cn != stem:
            raise IdentityError(f"{path}: the certificate's common name is {cn!r}, the file name says {stem!r}")
        try:
            check_id(field, cn)
        except ProtocolError as exc:
            raise IdentityError(f"{path}: common name: {exc}") from None
        if cn in reserved:
            raise IdentityError(f"{path}: the name {cn!r} is reserved; it cannot be in {folder}")
        _check_signed(path, cert, ca_path, ca)
        if cert.not_valid_after_utc.timestamp() <= now:
            log.warning("%s: the certificate of %r expired on %s; it cannot connect", path, cn,
                        cert.not_valid_after_utc.date().isoformat())
        names.append(cn)
    return tuple(sorted(names))


def load_identity(folder: str) -> Identity:
    """Read and check one identity folder (DIR/cloud, DIR/edges/<id> or DIR/dashboard)."""
    folder = os.path.abspath(folder)
    if not os.path.isdir(folder):
        raise IdentityError(f"identity folder {folder}: no such folder (make one with `selfdreamer-secure init`)"
                            if not os.path.exists(folder) else f"identity folder {folder}: not a folder")
    ca_path, cert_path, key_path = (os.path.join(folder, n) for n in (CA, CERT, KEY))
    ca = read_cert(ca_path)
    cert = read_cert(cert_path)
    key = read_private_key(key_path)

    _check_signed(cert_path, cert, ca_path, ca)
    now = time.time()
    not_after = cert.not_valid_after_utc.timestamp()
    if not_after <= now:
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
    role = _role(cn)
    base = dict(role=role, name=cn, folder=folder, ca=ca_path, cert=cert_path, key=key_path,
                not_after=not_after)
    if role == "reader":
        return Identity(**base)

    verify_path = os.path.join(folder, VERIFY)
    verify = read_public_key(verify_path)
    if not isinstance(verify, ed25519.Ed25519PublicKey):
        raise IdentityError(f"{verify_path}: not an Ed25519 public key")
    if role == "edge":
        try:
            check_id("edge_id", cn)
        except ProtocolError as exc:
            raise IdentityError(f"{cert_path}: common name: {exc}") from None
        return Identity(**base, verify_key=verify_path)

    signing_path = os.path.join(folder, SIGNING)
    signing = read_private_key(signing_path)
    if not isinstance(signing, ed25519.Ed25519PrivateKey):
        raise IdentityError(f"{signing_path}: not an Ed25519 private key")
    if _spki(signing.public_key()) != _spki(verify):
        raise IdentityError(f"{signing_path}: does not match {verify_path}")
    edges = _listed(os.path.join(folder, "edges"), ca_path, ca, field="edge_id",
                    reserved=(CLOUD_CN, READER_CN), now=now)
    readers = _listed(os.path.join(folder, "readers"), ca_path, ca, field="reader", reserved=(CLOUD_CN,),
                      now=now)
    overlap = set(edges) & set(readers)
    if overlap:
        raise IdentityError(f"{folder}: {sorted(overlap)[0]!r} is both in edges/ and in readers/")
    return Identity(**base, signing_key=signing_path, verify_key=verify_path, edges=edges,
                    readers=readers)

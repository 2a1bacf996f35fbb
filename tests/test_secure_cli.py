"""selfdreamer-secure, run as a real command: the files init and add-edge make (names, modes,
certificate contents, the chain), refusals that change nothing, `show`, load_identity on every
role and its errors, and the bundle in use: Zenoh mTLS between the cloud's router and an edge."""
import datetime as dt
import ipaddress
import logging
import os
import shutil
import stat
import subprocess
import sys
import threading
import time

import pytest
from cryptography import x509
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric import ec, ed25519
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from selfdreamer.common.identity import Identity, IdentityError, load_identity
from selfdreamer.deploy.secure import pki

SERVER, CLIENT = ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH
PUBLIC_FILES = ["ca.pem", "cloud/ca.pem", "cloud/cert.pem", "cloud/weights-verify.pem",
                "cloud/edges/edge-1.pem", "cloud/edges/edge-2.pem", "cloud/readers/dashboard.pem",
                "dashboard/ca.pem", "dashboard/cert.pem"]
PRIVATE_FILES = ["ca.key", "cloud/key.pem", "cloud/weights-signing.pem", "dashboard/key.pem"]
for _e in ("edge-1", "edge-2"):
    PUBLIC_FILES += [f"edges/{_e}/ca.pem", f"edges/{_e}/cert.pem", f"edges/{_e}/weights-verify.pem"]
    PRIVATE_FILES += [f"edges/{_e}/key.pem"]


def secure(*args, check=None):
    """Run the command; check=0 or 2 asserts the exit status (and no traceback on 2)."""
    proc = subprocess.run([sys.executable, "-m", "selfdreamer.deploy.secure.cli", *map(str, args)],
                          capture_output=True, text=True, timeout=120)
    if check is not None:
        assert proc.returncode == check, (proc.returncode, proc.stdout, proc.stderr)
    if proc.returncode == 2:
        assert "Traceback" not in proc.stderr, proc.stderr
    return proc


def one_error_line(proc) -> str:
    assert proc.returncode == 2, (proc.stdout, proc.stderr)
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("selfdreamer-secure: "), proc.stderr
    return lines[0]


def cert(path) -> x509.Certificate:
    with open(path, "rb") as fh:
        return x509.load_pem_x509_certificate(fh.read())


def cn(c: x509.Certificate) -> str:
    return c.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value


def tagged(c: x509.Certificate, name: str) -> str:
    """The common name a certificate of `name` must have: `<name>@<low 64 bits of its serial>`."""
    return f"{name}@{c.serial_number & (2 ** 64 - 1):016x}"


def ext(c: x509.Certificate, kind):
    return c.extensions.get_extension_for_class(kind).value


def snapshot(folder) -> dict:
    out = {}
    for root, dirs, files in os.walk(folder):
        for name in dirs + files:
            path = os.path.join(root, name)
            st = os.lstat(path)
            data = open(path, "rb").read() if stat.S_ISREG(st.st_mode) else None
            out[os.path.relpath(path, folder)] = (st.st_mode, st.st_mtime_ns, data)
    return out


@pytest.fixture(scope="module")
def bundle(tmp_path_factory):
    d = tmp_path_factory.mktemp("secure") / "bundle"
    proc = secure("init", d, "--edges", "edge-1,edge-2", check=0)
    assert "ca.key" in proc.stdout
    return d


@pytest.fixture(scope="module")
def other(tmp_path_factory):
    """A second, unrelated bundle (its own CA)."""
    d = tmp_path_factory.mktemp("secure") / "other"
    secure("init", d, "--edges", "edge-1", check=0)
    return d


# -- init -------------------------------------------------------------------------------------------

def test_init_creates_every_file_with_private_modes(bundle):
    files = {os.path.relpath(os.path.join(r, f), bundle) for r, _, fs in os.walk(bundle) for f in fs}
    assert files == set(PUBLIC_FILES) | set(PRIVATE_FILES)
    for rel in PRIVATE_FILES:
        assert stat.S_IMODE(os.stat(bundle / rel).st_mode) == 0o600, rel
    for rel in PUBLIC_FILES:
        assert stat.S_IMODE(os.stat(bundle / rel).st_mode) & 0o022 == 0, rel
    for rel in ("", "cloud", "edges", "edges/edge-1", "edges/edge-2", "dashboard"):
        assert stat.S_IMODE(os.stat(bundle / rel).st_mode) == 0o700, rel
    ca = (bundle / "ca.pem").read_bytes()
    for rel in ("cloud/ca.pem", "edges/edge-1/ca.pem", "dashboard/ca.pem"):
        assert (bundle / rel).read_bytes() == ca
    assert (bundle / "cloud/edges/edge-1.pem").read_bytes() == (bundle / "edges/edge-1/cert.pem").read_bytes()
    assert (bundle / "cloud/readers/dashboard.pem").read_bytes() == (bundle / "dashboard/cert.pem").read_bytes()


def test_certificates_have_the_right_names_usages_and_chain(bundle):
    ca = cert(bundle / "ca.pem")
    assert cn(ca) == "selfdreamer-ca" and ca.issuer == ca.subject
    bc = ext(ca, x509.BasicConstraints)
    assert bc.ca and bc.path_length == 0
    assert ext(ca, x509.KeyUsage).key_cert_sign
    now = dt.datetime.now(dt.timezone.utc)
    expected = {"cloud/cert.pem": ("cloud", {SERVER, CLIENT}, {x509.DNSName("localhost"),
                                                             x509.IPAddress(ipaddress.ip_address("127.0.0.1"))}),
                "edges/edge-1/cert.pem": ("edge-1", {CLIENT}, {x509.DNSName("edge-1")}),
                "edges/edge-2/cert.pem": ("edge-2", {CLIENT}, {x509.DNSName("edge-2")}),
                "dashboard/cert.pem": ("dashboard", {CLIENT}, None)}
    for rel, (name, usages, san) in expected.items():
        c = cert(bundle / rel)
        assert cn(c) == tagged(c, name), rel
        assert set(ext(c, x509.ExtendedKeyUsage)) == usages, rel
        assert not ext(c, x509.BasicConstraints).ca, rel
        if san is not None:
            assert set(ext(c, x509.SubjectAlternativeName)) == san, rel
        c.verify_directly_issued_by(ca)            # raises if the CA did not sign it
        assert isinstance(c.public_key(), ec.EllipticCurvePublicKey) and c.public_key().curve.name == "secp256r1"
        assert abs((c.not_valid_before_utc - (now - dt.timedelta(hours=1))).total_seconds()) < 120
        assert abs((c.not_valid_after_utc - (now + dt.timedelta(days=365))).total_seconds()) < 120
    # the weights keys: PKCS8 PEM private, SubjectPublicKeyInfo PEM public, one pair, same on the edges
    signing = serialization.load_pem_private_key((bundle / "cloud/weights-signing.pem").read_bytes(), None)
    verify = serialization.load_pem_public_key((bundle / "cloud/weights-verify.pem").read_bytes())
    assert isinstance(signing, ed25519.Ed25519PrivateKey) and isinstance(verify, ed25519.Ed25519PublicKey)
    assert b"BEGIN PRIVATE KEY" in (bundle / "cloud/weights-signing.pem").read_bytes()
    assert b"BEGIN PUBLIC KEY" in (bundle / "cloud/weights-verify.pem").read_bytes()
    verify.verify(signing.sign(b"weights"), b"weights")
    assert (bundle / "edges/edge-2/weights-verify.pem").read_bytes() == (bundle / "cloud/weights-verify.pem").read_bytes()
    for rel in ("ca.key", "cloud/key.pem", "edges/edge-1/key.pem"):
        assert b"BEGIN PRIVATE KEY" in (bundle / rel).read_bytes(), rel    # PKCS8, unencrypted


def test_hosts_go_into_the_cloud_certificate_and_days_are_honoured(tmp_path):
    secure("init", tmp_path / "b", "--edges", "e1", "--host", "10.1.2.3", "--host", "router.lan",
           "--days", "30", check=0)
    c = cert(tmp_path / "b/cloud/cert.pem")
    assert set(ext(c, x509.SubjectAlternativeName)) == {x509.IPAddress(ipaddress.ip_address("10.1.2.3")),
                                                        x509.DNSName("router.lan")}
    left = c.not_valid_after_utc - dt.datetime.now(dt.timezone.utc)
    assert dt.timedelta(days=29, hours=23) < left <= dt.timedelta(days=30)


def test_init_refuses_an_existing_bundle_and_changes_nothing(bundle):
    before = snapshot(bundle)
    line = one_error_line(secure("init", bundle, "--edges", "edge-9"))
    assert f"{bundle}/ca.pem exists" in line and "add-edge" in line
    assert snapshot(bundle) == before


def test_init_refuses_bad_arguments_before_writing(tmp_path):
    d = tmp_path / "b"
    for edges, needle in (("edge-1,edge-1", "given twice"), ("edge-1,cloud", "reserved"),
                          ("dashboard", "reserved"), ("-x", "may only use"), ("a/b", "may only use"),
                          ("x" * 129, "length 129"), ("", "at least one")):
        assert needle in one_error_line(secure("init", d, f"--edges={edges}")), edges
    assert "neither an IP" in one_error_line(secure("init", d, "--edges", "e1", "--host", "bad_name!"))
    assert secure("init", d, "--edges", "e1", "--days", "0").returncode == 2          # argparse
    assert secure("init", d).returncode == 2                                           # --edges missing
    assert not d.exists()
    (tmp_path / "file").write_text("x")
    assert "not a folder" in one_error_line(secure("init", tmp_path / "file", "--edges", "e1"))


def test_help_lists_the_subcommands():
    out = secure("--help", check=0).stdout
    assert all(word in out for word in ("init", "add-edge", "show"))
    assert secure().returncode == 2 and secure("frobnicate").returncode == 2


# -- add-edge ---------------------------------------------------------------------------------------

def test_add_edge_adds_to_both_places_and_refuses_duplicates_and_bad_ids(tmp_path):
    d = tmp_path / "b"
    secure("init", d, "--edges", "edge-1,edge-2", check=0)
    proc = secure("add-edge", d, "edge-3", check=0)
    assert "no restart needed" in proc.stdout and str(d / "edges/edge-3") in proc.stdout
    for rel in ("ca.pem", "cert.pem", "key.pem", "weights-verify.pem"):
        assert (d / "edges/edge-3" / rel).is_file(), rel
    assert stat.S_IMODE(os.stat(d / "edges/edge-3/key.pem").st_mode) == 0o600
    assert (d / "cloud/edges/edge-3.pem").read_bytes() == (d / "edges/edge-3/cert.pem").read_bytes()
    c = cert(d / "edges/edge-3/cert.pem")
    assert cn(c) == tagged(c, "edge-3") and set(ext(c, x509.ExtendedKeyUsage)) == {CLIENT}
    c.verify_directly_issued_by(cert(d / "ca.pem"))
    assert load_identity(str(d / "cloud")).edges == ("edge-1", "edge-2", "edge-3")
    assert load_identity(str(d / "edges/edge-3")).role == "edge"

    before = snapshot(d)
    assert "edge-3" in one_error_line(secure("add-edge", d, "edge-3"))
    assert "edge-1" in one_error_line(secure("add-edge", d, "edge-1"))
    for bad, needle in (("cloud", "reserved"), ("dashboard", "reserved"), ("../evil", "may only use"),
                        ("a b", "may only use"), (".hidden", "may only use")):
        assert needle in one_error_line(secure("add-edge", d, bad)), bad
    assert snapshot(d) == before
    # the cloud's copy alone also counts as "already there"
    os.unlink(d / "edges/edge-3/key.pem")
    shutil.rmtree(d / "edges/edge-3")
    assert "cloud/edges/edge-3.pem exists" in one_error_line(secure("add-edge", d, "edge-3"))


def test_add_edge_needs_the_ca(tmp_path):
    assert "no such folder" in one_error_line(secure("add-edge", tmp_path / "nope", "e1"))
    d = tmp_path / "b"
    secure("init", d, "--edges", "e1", check=0)
    shutil.move(d / "ca.key", tmp_path / "ca.key")
    line = one_error_line(secure("add-edge", d, "e2"))
    assert f"{d}/ca.key: missing" in line
    assert not (d / "edges/e2").exists() and not (d / "cloud/edges/e2.pem").exists()
    (d / "ca.key").write_text("garbage")
    assert "not a PEM private key" in one_error_line(secure("add-edge", d, "e2"))


# -- show ---------------------------------------------------------------------------------------------

def test_show_lists_every_certificate_and_marks_problems(tmp_path):
    d = tmp_path / "b"
    secure("init", d, "--edges", "edge-1,edge-2", check=0)
    out = secure("show", d, check=0).stdout
    rows = {line.split()[1]: line.split() for line in out.splitlines()[1:] if line.split()[0] in
            ("ca", "cloud", "edge", "reader")}
    assert set(rows) == {"selfdreamer-ca", "cloud", "edge-1", "edge-2", "dashboard"}
    assert [rows[n][0] for n in ("selfdreamer-ca", "cloud", "edge-1", "dashboard")] == ["ca", "cloud", "edge", "reader"]
    fp = cert(d / "edges/edge-1/cert.pem")
    assert rows["edge-1"][2] == fp.not_valid_after_utc.date().isoformat()
    assert rows["edge-1"][3] == "365"                                  # days left
    assert rows["edge-1"][4] == pki.fingerprint(fp) and len(rows["edge-1"][4]) == 16
    assert rows["edge-1"][5] == str(d / "edges/edge-1/cert.pem")
    pub = serialization.load_pem_public_key((d / "cloud/weights-verify.pem").read_bytes())
    key_id = pki.weights_key_id(pub)
    assert len(key_id) == 8 and f"weights key id: {key_id}" in out
    assert "attention" not in out

    # an edge in one place only, each way
    os.unlink(d / "cloud/edges/edge-2.pem")
    shutil.move(d / "edges/edge-1", tmp_path / "edge-1")
    out = secure("show", d, check=0).stdout
    line1 = next(x for x in out.splitlines() if " edge-1 " in x)
    line2 = next(x for x in out.splitlines() if " edge-2 " in x)
    assert "only in the cloud's list" in line1 and str(d / "cloud/edges/edge-1.pem") in line1
    assert "the cloud will refuse it" in line2
    assert "2 certificate(s) need attention" in out

    assert "no such folder" in one_error_line(secure("show", tmp_path / "nope"))
    (d / "cloud/cert.pem").unlink()
    (d / "cloud/cert.pem").write_text("not a certificate")
    assert f"{d}/cloud/cert.pem: not a PEM certificate" in one_error_line(secure("show", d))


def test_expired_certificates_are_marked_and_refused(tmp_path):
    d = tmp_path / "old"
    past = dt.datetime.now(dt.timezone.utc) - dt.timedelta(days=10)
    pki.init_bundle(str(d), ["edge-1"], days=2, now=past)
    out = secure("show", d, check=0).stdout
    for name in ("selfdreamer-ca", "cloud", "edge-1", "dashboard"):
        line = next(x for x in out.splitlines() if f" {name} " in x)
        assert "EXPIRED" in line and " -8 " in line, line
    with pytest.raises(IdentityError, match=r"edges/edge-1/cert.pem: expired"):
        load_identity(str(d / "edges/edge-1"))
    assert "expired" in one_error_line(secure("add-edge", d, "edge-2"))


# -- load_identity ----------------------------------------------------------------------------------

def test_load_identity_for_every_role(bundle):
    cloud = load_identity(str(bundle / "cloud"))
    assert isinstance(cloud, Identity)
    assert (cloud.role, cloud.name, cloud.edges, cloud.readers) == ("cloud", "cloud", ("edge-1", "edge-2"), ("dashboard",))
    assert cloud.cert == str(bundle / "cloud/cert.pem") and cloud.key == str(bundle / "cloud/key.pem")
    assert cloud.ca == str(bundle / "cloud/ca.pem")
    assert cloud.signing_key == str(bundle / "cloud/weights-signing.pem")
    assert cloud.verify_key == str(bundle / "cloud/weights-verify.pem")
    assert abs(cloud.not_after - (time.time() + 365 * 86400)) < 3600
    edge = load_identity(str(bundle / "edges/edge-2"))
    assert (edge.role, edge.name, edge.signing_key, edge.edges) == ("edge", "edge-2", "", ())
    assert edge.verify_key == str(bundle / "edges/edge-2/weights-verify.pem")
    dash = load_identity(str(bundle / "dashboard"))
    assert (dash.role, dash.name, dash.signing_key, dash.verify_key) == ("reader", "dashboard", "", "")


def copy_bundle(src, dst):
    shutil.copytree(src, dst)
    return dst


def test_load_identity_errors_name_the_file(tmp_path, bundle, other):
    edge = copy_bundle(bundle / "edges/edge-1", tmp_path / "edge")
    os.unlink(edge / "weights-verify.pem")
    with pytest.raises(IdentityError, match=f"{edge}/weights-verify.pem: missing"):
        load_identity(str(edge))
    for name in ("ca.pem", "cert.pem", "key.pem"):
        e = copy_bundle(bundle / "edges/edge-1", tmp_path / f"no-{name}")
        os.unlink(e / name)
        with pytest.raises(IdentityError, match=f"{e}/{name}: missing"):
            load_identity(str(e))
    with pytest.raises(IdentityError, match="no such folder"):
        load_identity(str(tmp_path / "nowhere"))

    # a certificate (and its key) from another CA, with this bundle's ca.pem
    mixed = copy_bundle(bundle / "edges/edge-1", tmp_path / "mixed")
    for name in ("cert.pem", "key.pem"):
        os.unlink(mixed / name)
        shutil.copy(other / "edges/edge-1" / name, mixed / name)
    with pytest.raises(IdentityError, match=f"{mixed}/cert.pem: not signed by the CA in {mixed}/ca.pem"):
        load_identity(str(mixed))

    # the key of another certificate
    wrong = copy_bundle(bundle / "edges/edge-1", tmp_path / "wrong")
    os.unlink(wrong / "key.pem")
    shutil.copy(bundle / "edges/edge-2/key.pem", wrong / "key.pem")
    with pytest.raises(IdentityError, match=f"{wrong}/key.pem: not the private key of {wrong}/cert.pem"):
        load_identity(str(wrong))

    # the cloud: an edge certificate from another CA in its list, a misnamed one, a foreign signing key
    cloud = copy_bundle(bundle / "cloud", tmp_path / "cloud")
    shutil.copy(other / "cloud/edges/edge-1.pem", cloud / "edges/edge-9.pem")
    with pytest.raises(IdentityError, match=f"{cloud}/edges/edge-9.pem: the certificate's common name is 'edge-1@[0-9a-f]{{16}}', "
                       "the file name says 'edge-9'"):
        load_identity(str(cloud))
    os.unlink(cloud / "edges/edge-9.pem")
    os.unlink(cloud / "edges/edge-1.pem")
    shutil.copy(other / "cloud/edges/edge-1.pem", cloud / "edges/edge-1.pem")
    with pytest.raises(IdentityError, match=f"{cloud}/edges/edge-1.pem: not signed by the CA"):
        load_identity(str(cloud))
    os.unlink(cloud / "edges/edge-1.pem")
    assert load_identity(str(cloud)).edges == ("edge-2",)
    os.unlink(cloud / "weights-signing.pem")
    shutil.copy(other / "cloud/weights-signing.pem", cloud / "weights-signing.pem")
    with pytest.raises(IdentityError, match=f"{cloud}/weights-signing.pem: does not match"):
        load_identity(str(cloud))
    os.unlink(cloud / "weights-signing.pem")
    with pytest.raises(IdentityError, match=f"{cloud}/weights-signing.pem: missing"):
        load_identity(str(cloud))

    (edge / "weights-verify.pem").write_text("junk")
    with pytest.raises(IdentityError, match=f"{edge}/weights-verify.pem: not a PEM public key"):
        load_identity(str(edge))


def test_a_key_readable_by_others_only_warns(tmp_path, bundle, caplog):
    edge = copy_bundle(bundle / "edges/edge-1", tmp_path / "edge")
    os.chmod(edge / "key.pem", 0o644)
    with caplog.at_level(logging.WARNING, logger="selfdreamer.common.identity"):
        assert load_identity(str(edge)).name == "edge-1"
    assert "key.pem: private key readable by group or others" in caplog.text


def test_files_are_created_exclusively(tmp_path):
    path = str(tmp_path / "f.pem")
    pki.write_new(path, b"one", 0o600)
    with pytest.raises(pki.PkiError, match="exists; refusing to overwrite"):
        pki.write_new(path, b"two", 0o600)
    assert open(path, "rb").read() == b"one" and os.listdir(tmp_path) == ["f.pem"]
    assert stat.S_IMODE(os.stat(path).st_mode) == 0o600


@pytest.mark.skipif(os.geteuid() == 0, reason="root reads any file")
def test_unreadable_files_are_one_line_errors(tmp_path):
    d = tmp_path / "b"
    secure("init", d, "--edges", "e1", check=0)
    os.chmod(d / "ca.key", 0)
    try:
        assert f"{d}/ca.key: cannot read" in one_error_line(secure("add-edge", d, "e2"))
        os.chmod(d / "edges/e1/key.pem", 0)
        with pytest.raises(IdentityError, match="key.pem: cannot read"):
            load_identity(str(d / "edges/e1"))
    finally:
        os.chmod(d / "ca.key", 0o600)
        os.chmod(d / "edges/e1/key.pem", 0o600)


def test_permission_denied_is_one_line_even_as_root(tmp_path, monkeypatch, capsys):
    """Root reads any file, so refuse the read in-process: the CLI still answers with one line."""
    import builtins
    from selfdreamer.deploy.secure import cli
    d = tmp_path / "b"
    secure("init", d, "--edges", "e1", check=0)
    real_open = builtins.open

    def guarded(path, *args, **kwargs):
        if str(path).endswith("ca.key") or str(path).endswith("e1/key.pem"):
            raise PermissionError(13, "Permission denied", str(path))
        return real_open(path, *args, **kwargs)
    monkeypatch.setattr(builtins, "open", guarded)
    assert cli.main(["add-edge", str(d), "e2"]) == 2
    assert capsys.readouterr().err == f"selfdreamer-secure: {d}/ca.key: cannot read: Permission denied\n"
    with pytest.raises(IdentityError, match=f"{d}/edges/e1/key.pem: cannot read: Permission denied"):
        load_identity(str(d / "edges/e1"))
    monkeypatch.undo()
    os.unlink(d / "ca.key")
    os.mkdir(d / "ca.key")
    assert f"{d}/ca.key: is a folder" in one_error_line(secure("add-edge", d, "e2"))


# -- in use: Zenoh mutual TLS ----------------------------------------------------------------------------

def test_the_bundle_works_for_zenoh_mtls(bundle, other):
    zenoh = pytest.importorskip("zenoh")
    from selfdreamer.deploy.relay import free_port
    from selfdreamer.protocol.session import SessionSpec
    from selfdreamer.protocol.transport import zenoh_config

    zenoh.init_log_from_env_or("error")
    cloud = load_identity(str(bundle / "cloud"))
    port = free_port()
    router = SessionSpec(mode="router", listen=(f"tls/localhost:{port}",), tls_root_ca=cloud.ca,
                         tls_certificate=cloud.cert, tls_private_key=cloud.key, tls_mtls=True)

    def client(ca, cert, key, host="localhost"):
        return zenoh_config(SessionSpec(mode="client", connect=(f"tls/{host}:{port}",), tls_root_ca=ca,
                                        tls_certificate=cert, tls_private_key=key, tls_mtls=True,
                                        open_timeout_s=2))

    got: list[bytes] = []
    arrived = threading.Event()

    def on_sample(sample):
        got.append(sample.payload.to_bytes())
        arrived.set()

    with zenoh.open(zenoh_config(router)) as rs:
        sub = rs.declare_subscriber("selfdreamer/secure-test/**", on_sample)
        edge = load_identity(str(bundle / "edges/edge-1"))
        with zenoh.open(client(edge.ca, edge.cert, edge.key)) as es:
            assert es.info.routers_zid()
            deadline = time.monotonic() + 20
            while not arrived.is_set() and time.monotonic() < deadline:
                es.put("selfdreamer/secure-test/edge-1", b"hello over mTLS")
                arrived.wait(0.2)
        assert got and got[0] == b"hello over mTLS"
        dash = load_identity(str(bundle / "dashboard"))           # by IP: the SAN's 127.0.0.1
        with zenoh.open(client(dash.ca, dash.cert, dash.key, host="127.0.0.1")) as ds:
            assert ds.info.routers_zid()
        # another CA's edge certificate, even trusting the right CA, is not let in
        foreign = other / "edges/edge-1"
        with pytest.raises(zenoh.ZError):
            with zenoh.open(client(edge.ca, str(foreign / "cert.pem"), str(foreign / "key.pem"))):
                pass
        # an edge that trusts another CA refuses the router
        with pytest.raises(zenoh.ZError):
            with zenoh.open(client(str(foreign / "ca.pem"), str(foreign / "cert.pem"), str(foreign / "key.pem"))):
                pass
        sub.undeclare()

"""Issue 19, findings 6 and 7: one bad edge hurts nobody else.

6. Revocation survives re-issue. An attacker keeps a copy of edge-2's identity folder; the operator
   runs `selfdreamer-secure revoke DIR edge-2` while a secure cloud runs (real processes, real TLS):
   the copy is refused within 10 s, without restarting the cloud, and edge-1 carries on. After
   `add-edge DIR edge-2` the new certificate is admitted and the old copy still is not, also after
   a restart (stand-alone router). Unit tests: the list's file format, the CLI's one-line errors,
   certificates from before per-certificate names, the weights key's revocation on the edges.
7. Least privilege in files: a stand-alone router runs from a copy of DIR/cloud without the weights
   keys; deploy/compose.secure.yaml mounts each service its own identity folder only (never
   ca.key, the signing key or another edge's key); the default outbox, which holds the
   anti-rollback record, is in a persistent per-user data folder, not under /tmp.
"""
import datetime as dt
import json
import logging
import os
import shutil
import subprocess
import sys
import time

import pytest
from cryptography import x509
from cryptography.hazmat.primitives import hashes
from cryptography.x509.oid import NameOID

from selfdreamer.common import revocation
from selfdreamer.common.admission import AdmissionWatch, access_control_of
from selfdreamer.common.identity import IdentityError, load_identity
from selfdreamer.deploy.secure import pki
from selfdreamer.deploy.relay import free_port

HERE = os.path.dirname(os.path.abspath(__file__))
PY = sys.executable
ENV_SET = ["env.time_limit=40", "env.render=fast"]          # 20 policy steps per episode (as test_integration)
EDGE_SET = ENV_SET + ["edge.chunk_steps=8", "edge.stats_every_s=0.5", "edge.retry_min_s=0.1", "edge.retry_max_s=1.0",
                      "edge.ack_timeout_s=5", "edge.step_hz=40"]


def secure(*args, check=None):
    proc = subprocess.run([PY, "-m", "selfdreamer.deploy.secure.cli", *map(str, args)],
                          capture_output=True, text=True, timeout=120)
    if check is not None:
        assert proc.returncode == check, (proc.returncode, proc.stdout, proc.stderr)
    return proc


def one_error_line(proc) -> str:
    assert proc.returncode == 2, (proc.stdout, proc.stderr)
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("selfdreamer-secure: ") and "Traceback" not in proc.stderr, \
        proc.stderr
    return lines[0]


def cn_of(path) -> str:
    cert = x509.load_pem_x509_certificate(open(path, "rb").read())
    return cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value


def subjects(ident) -> dict:
    return {s["id"]: s["cert_common_names"] for s in access_control_of(ident)["subjects"]}


@pytest.fixture
def bundle(tmp_path):
    d = tmp_path / "ids"
    pki.init_bundle(str(d), ["edge-1", "edge-2"])
    return d


# ----------------------------------------------------------------------------- the list's format

def test_the_revocation_list_round_trips_and_only_grows(bundle, tmp_path):
    path = str(tmp_path / "revoked.json")
    empty = revocation.load(path)                               # no file: nothing is revoked
    assert len(empty) == 0 and empty.path == path
    cert = x509.load_pem_x509_certificate((bundle / "edges/edge-2/cert.pem").read_bytes())
    cn = cn_of(bundle / "edges/edge-2/cert.pem")
    one = empty.with_certificate(cert, "edge-2", cn, "stolen")
    assert one.with_certificate(cert, "edge-2", cn) is one       # revoking twice adds nothing
    revocation.save(one)
    assert os.stat(path).st_mode & 0o777 == 0o644
    doc = json.loads(open(path).read())
    assert doc["format"] == "selfdreamer-revocations" and doc["version"] == 1
    (entry,) = doc["certificates"]
    assert entry["name"] == "edge-2" and entry["common_name"] == cn and entry["reason"] == "stolen"
    assert entry["sha256"] == cert.fingerprint(hashes.SHA256()).hex()
    assert entry["serial"] == f"{cert.serial_number:x}" and cn.endswith(entry["serial"][-16:])
    back = revocation.load(path)
    assert back.certificate(cert, cn)["sha256"] == entry["sha256"]
    assert back.common_name_revoked(cn) and not back.common_name_revoked("edge-2")
    other = x509.load_pem_x509_certificate((bundle / "edges/edge-1/cert.pem").read_bytes())
    assert back.certificate(other, cn_of(bundle / "edges/edge-1/cert.pem")) is None
    with pytest.raises(revocation.RevocationError, match="refusing to drop 1 revoked entries"):
        revocation.save(empty)                                   # revocations are never undone
    assert len(revocation.load(path)) == 1


@pytest.mark.parametrize("text, needle", [
    ("{not json", "not JSON"),
    ("[]", 'expected "format": "selfdreamer-revocations"'),
    ('{"format": "selfdreamer-revocations", "version": 2}', "version 2; this program reads version 1"),
    ('{"format": "selfdreamer-revocations", "version": 1, "certificates": {}}', "certificates: expected a list"),
    ('{"format": "selfdreamer-revocations", "version": 1, "certificates": [{"name": "e"}]}',
     "certificates[0]: needs 'common_name'"),
    ('{"format": "selfdreamer-revocations", "version": 1, "weights_keys": [{"key_id": "k", "sha256": "AB"}]}',
     "weights_keys[0]: sha256 'AB' is not 64 lower-case hex digits"),
])
def test_a_bad_list_is_one_error_naming_the_file(tmp_path, text, needle):
    path = tmp_path / "revoked.json"
    path.write_text(text)
    with pytest.raises(revocation.RevocationError) as err:
        revocation.load(str(path))
    assert str(err.value).startswith(f"{path}: ") and needle in str(err.value) and "\n" not in str(err.value)


# ----------------------------------------------------------------------------- the CLI

def test_revoke_writes_the_list_everywhere_and_add_edge_issues_a_new_certificate(bundle):
    old_cn = cn_of(bundle / "edges/edge-2/cert.pem")
    assert old_cn.startswith("edge-2@") and len(old_cn) == len("edge-2@") + 16
    before = load_identity(str(bundle / "cloud"))
    assert subjects(before)["edge:edge-2"] == [old_cn] and subjects(before)["cloud"] == [before.common_name]

    out = secure("revoke", bundle, "edge-2", "--reason", "stolen", check=0).stdout
    assert f"revoked edge-2: certificate {old_cn}" in out and "within 10 s" in out and "add-edge" in out
    listed = bundle / "cloud/revoked.json"
    for folder in ("edges/edge-1", "dashboard"):                 # a copy in every identity folder
        assert (bundle / folder / "revoked.json").read_bytes() == listed.read_bytes()
    assert not (bundle / "cloud/edges/edge-2.pem").exists() and not (bundle / "edges/edge-2").exists()
    (aside,) = (bundle / "revoked").iterdir()
    assert aside.name == f"edge-2-{old_cn.split('@')[1]}"
    with pytest.raises(IdentityError, match=r"cert.pem: revoked on .*this identity can no longer connect"):
        load_identity(str(aside))                                # the moved-aside folder knows it
    cloud = load_identity(str(bundle / "cloud"))
    assert cloud.edges == ("edge-1",) and "edge:edge-2" not in subjects(cloud)
    assert "revoked: edge-2" in secure("show", bundle, check=0).stdout

    secure("add-edge", bundle, "edge-2", check=0)
    new_cn = cn_of(bundle / "edges/edge-2/cert.pem")
    assert new_cn != old_cn and new_cn.startswith("edge-2@")
    assert (bundle / "edges/edge-2/revoked.json").read_bytes() == listed.read_bytes()
    cloud = load_identity(str(bundle / "cloud"))
    assert cloud.edges == ("edge-1", "edge-2") and subjects(cloud)["edge:edge-2"] == [new_cn]   # only the new one
    assert load_identity(str(bundle / "edges/edge-2")).name == "edge-2"
    # the old certificate put back into the cloud's list stays refused: it is in revoked.json
    shutil.copy(aside / "cert.pem", bundle / "cloud/edges/edge-2.pem")
    assert load_identity(str(bundle / "cloud")).edges == ("edge-1",)


def test_revoke_errors_are_one_line(bundle, tmp_path):
    for args, needle in (((), "give an EDGE_ID or --weights-key"),
                         (("edge-1", "--weights-key"), "give an EDGE_ID or --weights-key"),
                         (("edge-9",), "no certificate of 'edge-9'"),
                         (("cloud",), "only edge identities can be revoked"),
                         (("Dashboard",), "only edge identities can be revoked"),
                         (("../x",), "may only use")):
        assert needle in one_error_line(secure("revoke", bundle, *args)), args
    assert "no such folder" in one_error_line(secure("revoke", tmp_path / "nope", "edge-1"))
    (bundle / "cloud/revoked.json").write_text("{}")
    line = one_error_line(secure("revoke", bundle, "edge-1"))
    assert f"{bundle}/cloud/revoked.json: not a revocation list" in line
    assert (bundle / "edges/edge-1").is_dir()                    # nothing moved
    line = one_error_line(secure("add-edge", bundle, "edge-1"))
    assert "already in the bundle" in line and "revoke" in line


def test_a_broken_list_stops_the_processes_with_one_line(bundle):
    (bundle / "edges/edge-1/revoked.json").write_text("[1, 2")
    with pytest.raises(IdentityError, match=r"edges/edge-1/revoked.json: not JSON"):
        load_identity(str(bundle / "edges/edge-1"))


def test_certificates_from_before_the_tags_keep_working_and_can_be_replaced(bundle, caplog):
    """A bundle made by the previous `init` (common name = the bare name) is still accepted; the
    cloud says what the bare names cannot do; revoke + add-edge replaces one with a tagged one."""
    ca_key = pki.read_private_key(str(bundle / "ca.key"))
    ca = pki.read_cert(str(bundle / "ca.pem"))
    for edge in ("edge-1", "edge-2"):                            # re-sign the edges as the old init did
        key = pki.read_private_key(str(bundle / f"edges/{edge}/key.pem"))
        old = pki.read_cert(str(bundle / f"edges/{edge}/cert.pem"))
        cert = (x509.CertificateBuilder().subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, edge)]))
                .issuer_name(ca.subject).public_key(key.public_key()).serial_number(x509.random_serial_number())
                .not_valid_before(old.not_valid_before_utc).not_valid_after(old.not_valid_after_utc)
                .sign(ca_key, hashes.SHA256()))
        for path in (bundle / f"edges/{edge}/cert.pem", bundle / f"cloud/edges/{edge}.pem"):
            os.unlink(path)
            path.write_bytes(pki.cert_pem(cert))
    assert load_identity(str(bundle / "edges/edge-1")).name == "edge-1"
    with caplog.at_level(logging.WARNING):
        cloud = load_identity(str(bundle / "cloud"))
    assert subjects(cloud)["edge:edge-1"] == ["edge-1"] and subjects(cloud)["edge:edge-2"] == ["edge-2"]
    assert "edge-1, edge-2 predate per-certificate names" in caplog.text and "revoke" in caplog.text
    secure("revoke", bundle, "edge-2", check=0)
    secure("add-edge", bundle, "edge-2", check=0)
    new = subjects(load_identity(str(bundle / "cloud")))["edge:edge-2"]
    assert new == [cn_of(bundle / "edges/edge-2/cert.pem")] and new[0] != "edge-2"   # the bare name is out


def test_a_tag_that_is_not_the_serial_is_refused(bundle):
    """A certificate whose tag does not carry its own serial was not issued by selfdreamer-secure."""
    ca_key = pki.read_private_key(str(bundle / "ca.key"))
    ca = pki.read_cert(str(bundle / "ca.pem"))
    key = pki.read_private_key(str(bundle / "edges/edge-1/key.pem"))
    cert = (x509.CertificateBuilder()
            .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "edge-1@0000000000000001")]))
            .issuer_name(ca.subject).public_key(key.public_key()).serial_number(2)
            .not_valid_before(dt.datetime.now(dt.timezone.utc) - dt.timedelta(hours=1))
            .not_valid_after(dt.datetime.now(dt.timezone.utc) + dt.timedelta(days=1)).sign(ca_key, hashes.SHA256()))
    os.unlink(bundle / "cloud/edges/edge-1.pem")
    (bundle / "cloud/edges/edge-1.pem").write_bytes(pki.cert_pem(cert))
    with pytest.raises(IdentityError, match="does not carry the certificate's serial"):
        load_identity(str(bundle / "cloud"))


def test_an_edge_id_too_long_for_a_tagged_common_name_is_refused(tmp_path):
    line = one_error_line(secure("init", tmp_path / "b", "--edges", "e" * 48))
    assert "at most 47 characters" in line and not (tmp_path / "b").exists()


# ----------------------------------------------------------------------------- reload on change

def test_the_admission_watch_applies_changes_once_they_hold_still_and_fails_closed(bundle):
    ident = load_identity(str(bundle / "cloud"), signing=False)
    acl = json.dumps(access_control_of(ident))
    watch = AdmissionWatch(ident.folder, acl, ident.common_name)
    assert watch() is None                                        # nothing changed
    secure("revoke", bundle, "edge-2", check=0)
    assert watch() is None                                        # seen once: it may still be changing
    new = json.loads(watch())
    ids = [s["id"] for s in new["subjects"]]
    assert "edge:edge-2" not in ids and "edge:edge-1" in ids
    assert watch() is None
    (bundle / "cloud/revoked.json").write_text("garbage")         # unreadable: nobody but the cloud
    assert watch() is None
    closed = json.loads(watch())
    assert [s["id"] for s in closed["subjects"]] == ["cloud"]


# ----------------------------------------------------------------------------- the weights key (edges' verifiers)

def test_a_revoked_weights_key_is_refused_by_running_edges_and_replaced(bundle):
    from selfdreamer.protocol import ProtocolError
    from selfdreamer.protocol.signing import Signer, Verifier, load_signing_key, load_verify_key
    edge = bundle / "edges/edge-1"
    old_signer = Signer(load_signing_key(bundle / "cloud/weights-signing.pem"))
    key = load_verify_key(edge / "weights-verify.pem")
    verifier = Verifier(key, distrusted=revocation.Watch(str(edge / "revoked.json"), every_s=0).weights_key_check(key))
    data = old_signer.sign(_weights_message())
    verifier.verify(data)                                         # trusted so far

    out = secure("revoke", bundle, "--weights-key", "--reason", "leaked", check=0).stdout
    assert f"revoked weights key {old_signer.key_id}" in out
    with pytest.raises(ProtocolError, match=f"key {old_signer.key_id} is no longer trusted: revoked on"):
        verifier.verify(data)                                     # the running edge, no restart
    new_key = load_verify_key(edge / "weights-verify.pem")
    assert load_verify_key(bundle / "cloud/weights-verify.pem").public_bytes_raw() == new_key.public_bytes_raw()
    new_signer = Signer(load_signing_key(bundle / "cloud/weights-signing.pem"))
    assert new_signer.key_id != old_signer.key_id
    Verifier(new_key).verify(new_signer.sign(_weights_message()))
    assert load_identity(str(edge)).verify_key and load_identity(str(bundle / "cloud")).signing_key
    # a robot that got the new list but still holds the old public key is told what to copy
    stale = bundle / "stale-edge"
    shutil.copytree(edge, stale)
    os.unlink(stale / "weights-verify.pem")
    (stale / "weights-verify.pem").write_bytes(pki.public_pem(key))
    with pytest.raises(IdentityError, match="weights key .* was revoked .*copy the new weights-verify.pem"):
        load_identity(str(stale))
    assert "REVOKED" not in secure("show", bundle, check=0).stdout.split("weights key id:")[1].splitlines()[0]


def _weights_message() -> bytes:
    from selfdreamer.common.config import load_config
    from selfdreamer.common.policy import Policy
    from selfdreamer.common.weights import export_policy, fingerprint
    from selfdreamer.protocol import PolicyWeights, encode
    cfg = load_config("debug")
    return encode(PolicyWeights(run_id="r", version=1, fingerprint=fingerprint(cfg.model, 6), dtype="float16",
                                updates=1, env_steps=0, tensors=export_policy(Policy(cfg.model, 6), "float16")))


# ----------------------------------------------------------------------------- finding 7: files

def test_a_router_needs_no_weights_key(bundle, tmp_path):
    from selfdreamer.deploy.router import secure_settings
    here = tmp_path / "router-host"
    shutil.copytree(bundle / "cloud", here, ignore=shutil.ignore_patterns("weights-*.pem"))
    settings = secure_settings(str(here), ["tls/0.0.0.0:7447"], [])
    assert settings["tls_certificate"] == str(here / "cert.pem") and settings["tls_mtls"]
    acl = json.loads(settings["access_control"])
    assert {s["id"] for s in acl["subjects"]} == {"cloud", "edge:edge-1", "edge:edge-2", "reader:dashboard"}
    assert callable(settings["access_control_reload"])
    with pytest.raises(IdentityError, match="weights-verify.pem: missing"):
        load_identity(str(here))                                  # the cloud itself does need them


def test_compose_secure_mounts_each_service_its_own_identity_only():
    from test_compose import SECURE, docker_config, needs_compose  # noqa: F401
    from selfdreamer.deploy.compose import load_project
    if needs_compose.args[0]:
        pytest.skip(needs_compose.kwargs["reason"])
    svcs = docker_config(SECURE, {"SD_SECURE": "/S", "SD_EDGE_ID": "edge-7"})["services"]
    mounts = {name: {v["source"]: (v["target"], v.get("read_only")) for v in s["volumes"] if v["source"].startswith("/S")}
              for name, s in svcs.items()}
    assert mounts == {"cloud": {"/S/cloud": ("/secure/cloud", True)},
                      "edge": {"/S/edges/edge-7": ("/secure/edges/edge-7", True)},
                      "dashboard": {"/S/dashboard": ("/secure/dashboard", True)}}
    flag = lambda cmd: cmd[cmd.index("--secure") + 1]             # noqa: E731
    assert [flag(svcs[n]["command"]) for n in ("cloud", "edge", "dashboard")] == \
        ["/secure/cloud", "/secure/edges/edge-7", "/secure/dashboard"]
    # the launcher (local processes, one user): replica i still gets DIR/edges/edge-i
    project = load_project(SECURE, environ={"SD_SECURE": "/S", "SD_LOGDIR": "/L"})
    assert flag(project.local_process("edge", 2)[0]) == "/S/edges/edge-2"
    assert flag(project.local_process("cloud", 1)[0]) == "/S/cloud"


def test_the_default_outbox_is_a_persistent_per_user_folder(tmp_path, monkeypatch):
    from selfdreamer.edge import api
    from selfdreamer.edge.outbox import default_root
    from selfdreamer.protocol.testing import FakeNetwork
    home = os.path.expanduser("~")
    assert default_root("r", "e", {}) == os.path.join(home, ".local/share/selfdreamer/outbox/r/e")
    assert default_root("r", "e", {"XDG_DATA_HOME": "/data"}) == "/data/selfdreamer/outbox/r/e"
    assert default_root("r", "e", {"XDG_DATA_HOME": "relative"}).startswith(home)     # the spec: ignored
    monkeypatch.setenv("XDG_DATA_HOME", str(tmp_path / "data"))
    with api.Edge(task="tests.tiny_env:make", mask_period=2, preset="debug", transport=FakeNetwork().transport("e"),
                  run_id="r", edge_id="e") as edge:
        assert edge.process.outbox.root == str(tmp_path / "data/selfdreamer/outbox/r/e")
        assert not edge.process.outbox.root.startswith("/tmp/selfdreamer-outbox")


# ----------------------------------------------------------------------------- finding 6: real processes

def probe_lines(path):
    out = []
    for line in open(path).read().splitlines():
        parts = line.split()
        if len(parts) == 4 and parts[0] == "probe":
            out.append((float(parts[1]), parts[2] == "1"))
    return out


def wait_for(pred, timeout, what, logs=()):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return
        time.sleep(0.2)
    text = "\n".join(f"--- {p}\n{open(p).read()[-2000:]}" for p in logs if os.path.exists(p))
    pytest.fail(f"timed out after {timeout}s waiting for {what}\n{text}")


def answered_since(path, t):
    return [ok for when, ok in probe_lines(path) if when >= t]


def check_revocation_and_reissue(tmp_path, ids, stolen, endpoint, start, logs, sync=lambda: None):
    """The attack of finding 6 against a running router; returns (time to refuse, time to admit).
    `sync()` copies what the operator changed in DIR/cloud to the router's folder."""
    start("old", [os.path.join(HERE, "secure_probe.py"), endpoint, str(stolen), "sec", "edge-2", "90"])
    start("edge1", [os.path.join(HERE, "secure_probe.py"), endpoint, str(ids / "edges/edge-1"), "sec", "edge-1", "90"])
    old, edge1 = str(tmp_path / "old.log"), str(tmp_path / "edge1.log")
    wait_for(lambda: any(answered_since(old, 0)) and any(answered_since(edge1, 0)), 60,
             "both certificates to be admitted before the revocation", logs)
    secure("revoke", ids, "edge-2", "--reason", "stolen", check=0)
    sync()
    revoked_at = time.time()
    wait_for(lambda: len(answered_since(old, revoked_at + 10)) >= 8, 40, "probes after the revocation", logs)
    last_ok = max((when for when, ok in probe_lines(old) if ok), default=0.0)
    refused_after = last_ok - revoked_at
    assert refused_after < 10, f"the revoked certificate was still answered {refused_after:.1f}s after revoke"
    assert not any(answered_since(old, revoked_at + 10))
    assert sum(answered_since(edge1, revoked_at + 6)) >= 5, "edge-1 must carry on"

    secure("add-edge", ids, "edge-2", check=0)
    sync()
    issued_at = time.time()
    start("new", [os.path.join(HERE, "secure_probe.py"), endpoint, str(ids / "edges/edge-2"), "sec", "edge-2", "60"])
    new = str(tmp_path / "new.log")
    wait_for(lambda: any(answered_since(new, 0)), 30, "the re-issued certificate to be admitted", logs)
    admitted_after = min(when for when, ok in probe_lines(new) if ok) - issued_at
    assert admitted_after < 10
    now = time.time()
    wait_for(lambda: len(answered_since(old, now)) >= 4, 20, "more probes of the old one", logs)
    assert not any(answered_since(old, revoked_at + 10)), "the old certificate was admitted again"
    return refused_after, admitted_after


class Started:
    def __init__(self, folder):
        from selfdreamer.benchmarks.children import Children
        self.folder, self.children, self.procs = folder, Children(), {}

    def __call__(self, name, args):
        self.procs[name] = self.children.start([PY, *args], os.path.join(self.folder, f"{name}.log"))
        return self.procs[name]

    def logs(self):
        return [os.path.join(self.folder, f"{n}.log") for n in self.procs]


@pytest.mark.slow
@pytest.mark.timeout(400)
def test_revoke_on_a_running_secure_cloud_refuses_the_old_certificate_for_good(tmp_path):
    """Finding 6 as the attack ran it: a real `selfdreamer-cloud --secure` (its embedded router)."""
    ids = tmp_path / "ids"
    secure("init", ids, "--edges", "edge-1,edge-2", check=0)
    stolen = tmp_path / "stolen-edge-2"
    shutil.copytree(ids / "edges/edge-2", stolen)                 # what the attacker keeps
    port = free_port()
    start = Started(str(tmp_path))
    try:
        cloud = start("cloud", ["-m", "selfdreamer.cloud.cli", "--preset", "debug", "--run-id", "sec", "--logdir",
                                str(tmp_path / "cloud"), "--workers", "0", "--deadline", "300", "--log-level", "INFO",
                                *[a for kv in ENV_SET + ["train.threads=1", "train.steps=10000000"] for a in ("--set", kv)],
                                "--listen", f"tls/127.0.0.1:{port}", "--secure", str(ids / "cloud")])
        log = str(tmp_path / "cloud.log")
        wait_for(lambda: "cloud serving" in open(log).read() or cloud.poll() is not None, 120, "the cloud", [log])
        assert cloud.poll() is None, open(log).read()[-3000:]
        # a real edge-1 uploads all along: the cloud's reopens must not disturb it for long
        outbox = tmp_path / "outbox-edge-1"
        edge = start("edge-1", ["-m", "selfdreamer.edge.cli", "--preset", "debug", "--run-id", "sec", "--server",
                                f"tls/localhost:{port}", "--secure", str(ids / "edges/edge-1"), "--mask-period", "2",
                                "--seed", "1", "--outbox", str(outbox), "--deadline", "250", "--summary",
                                str(tmp_path / "edge-1.json"), "--log-level", "INFO",
                                *[a for kv in EDGE_SET for a in ("--set", kv)]])
        refused, admitted = check_revocation_and_reissue(tmp_path, ids, stolen, f"tls/localhost:{port}",
                                                         start, start.logs())
        assert cloud.poll() is None, "the cloud was not restarted: it must still be the same process"
        text = open(log).read()
        assert text.count("router reopened with the new access control") >= 2, text[-3000:]
        # a chunk the edge wrote after the last reopen is acknowledged (and so removed from its outbox)
        after = set(os.listdir(outbox))
        wait_for(lambda: any(n.endswith(".chunk") for n in os.listdir(outbox) if n not in after), 60,
                 "edge-1 to write a chunk after the reopens", start.logs())
        fresh = {n for n in os.listdir(outbox) if n.endswith(".chunk") and n not in after}
        wait_for(lambda: not fresh & set(os.listdir(outbox)), 60, "edge-1's new chunk to be acknowledged",
                 start.logs())
        edge.terminate()
        edge.wait(60)
        counters = json.load(open(tmp_path / "edge-1.json"))["counters"]
        assert counters["acked"] > 0 and counters["weights_rejected_signature"] == 0, counters
        print(f"refused {refused:.1f}s after revoke, re-issued admitted {admitted:.1f}s after add-edge; "
              f"edge-1 acked {counters['acked']} chunks")
    finally:
        start.children.close()


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_a_router_without_the_weights_keys_applies_revocations_live_and_after_a_restart(tmp_path):
    """Findings 6 and 7 on a stand-alone router whose folder holds no weights key at all."""
    ids = tmp_path / "ids"
    secure("init", ids, "--edges", "edge-1,edge-2", check=0)
    stolen = tmp_path / "stolen-edge-2"
    shutil.copytree(ids / "edges/edge-2", stolen)
    here = tmp_path / "router-host"                               # the router's copy of DIR/cloud: no weights key
    shutil.copytree(ids / "cloud", here, ignore=shutil.ignore_patterns("weights-*.pem"))
    assert not list(here.glob("weights-*"))

    def sync():                                                   # what the operator copies to the router host
        for rel in ("revoked.json", "edges/edge-2.pem"):
            if (ids / "cloud" / rel).exists():
                shutil.copy(ids / "cloud" / rel, here / f"{rel}.part")
                os.replace(here / f"{rel}.part", here / rel)
    port = free_port()
    endpoint = f"tls/localhost:{port}"
    router_args = ["-m", "selfdreamer.deploy.router", "--listen", f"tls/127.0.0.1:{port}", "--secure",
                   str(here), "--deadline", "200", "--log-level", "INFO"]
    start = Started(str(tmp_path))
    try:
        router = start("router", router_args)
        log = str(tmp_path / "router.log")
        wait_for(lambda: "routing on" in open(log).read() or router.poll() is not None, 60, "the router", [log])
        assert router.poll() is None, open(log).read()
        # the learner's stand-in holds the cloud's TLS identity (a real cloud needs the signing key)
        start("serve", [os.path.join(HERE, "secure_probe.py"), endpoint, str(ids / "cloud"), "sec", "--serve", "200"])
        check_revocation_and_reissue(tmp_path, ids, stolen, endpoint, start, start.logs(), sync)

        router.terminate()                                        # and after a restart
        assert router.wait(20) == 0
        restarted = time.time()
        router = start("router2", router_args)
        log2 = str(tmp_path / "router2.log")
        wait_for(lambda: "routing on" in open(log2).read(), 60, "the restarted router", [log2])
        new, old = str(tmp_path / "new.log"), str(tmp_path / "old.log")
        wait_for(lambda: any(answered_since(new, restarted)) and len(answered_since(old, restarted)) >= 12, 60,
                 "probes after the restart", start.logs())
        assert not any(answered_since(old, restarted)), "the old certificate was admitted after a restart"
    finally:
        start.children.close()


def test_a_reopened_router_declares_everything_again(tmp_path):
    """Transport.reopen (what a new access control triggers): the router's queryable, subscriber,
    token and liveliness watcher work on the new session, and a client reconnects by itself."""
    from selfdreamer.protocol.session import SessionSpec
    from selfdreamer.protocol.transport import Transport
    port = free_port()
    router_spec = SessionSpec(mode="router", listen=(f"tcp/127.0.0.1:{port}",))
    got, alive = [], []
    with Transport.open(router_spec) as router, \
            Transport.open(SessionSpec(mode="client", connect=(f"tcp/127.0.0.1:{port}",))) as client:
        router.serve("t/ask", lambda req: req.reply(b"answer"))
        router.subscribe("t/tell", lambda m: got.append(m.payload))
        router.token("t/alive/router")
        router.watch_alive("t/alive/*", lambda key, up: alive.append((key, up)))
        client.token("t/alive/client")

        def works(after):
            end = time.monotonic() + 15
            while time.monotonic() < end:
                client.put("t/tell", b"x")
                if [r.payload for r in client.get("t/ask", timeout=1.0)] == [b"answer"] and len(got) > after \
                        and "t/alive/router" in client.alive("t/alive/*", timeout=1.0):
                    return True
                time.sleep(0.2)
            return False
        assert works(0)
        took = router.reopen(router_spec)
        assert took < 5
        assert works(len(got)), "the client did not get the router's declarations back"
        end = time.monotonic() + 10
        while alive.count(("t/alive/client", True)) < 2 and time.monotonic() < end:
            time.sleep(0.1)
        client_events = [up for key, up in alive if key == "t/alive/client"]
        assert client_events[:3] == [True, False, True], alive    # gone with the old session, back on the new

"""TLS and QUIC links: a router apart from the cloud listens on tls/, the cloud and an edge connect
with the CA's certificate and the run goes through; an edge holding another CA gets nothing in;
settings that cannot work are refused by name before anything is opened."""
import os
import shutil
import subprocess
import time

import pytest

from selfdreamer.cloud.store import ChunkStore
from selfdreamer.deploy.relay import free_port
from selfdreamer.protocol.session import SessionSpec, TransportError

from test_integration import Procs, cloud_args, edge_args

pytestmark = pytest.mark.skipif(shutil.which("openssl") is None, reason="needs the openssl command")


def make_certs(folder) -> dict[str, str]:
    """A CA, a router certificate it signed (localhost, 127.0.0.1), and an unrelated CA."""
    def run(*args):
        subprocess.run(["openssl", *args], check=True, capture_output=True, cwd=folder)
    ec = ["-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes"]
    run("req", "-x509", *ec, "-keyout", "ca.key", "-out", "ca.pem", "-days", "2", "-subj", "/CN=sd-test-ca")
    run("req", "-x509", *ec, "-keyout", "other.key", "-out", "other.pem", "-days", "2", "-subj", "/CN=other-ca")
    run("req", *ec, "-keyout", "router.key", "-out", "router.csr", "-subj", "/CN=localhost")
    with open(os.path.join(folder, "ext.cnf"), "w") as fh:
        fh.write("subjectAltName=DNS:localhost,IP:127.0.0.1\nbasicConstraints=CA:FALSE\n"
                 "extendedKeyUsage=serverAuth,clientAuth\n")
    run("x509", "-req", "-in", "router.csr", "-CA", "ca.pem", "-CAkey", "ca.key", "-CAcreateserial",
        "-out", "router.pem", "-days", "2", "-extfile", "ext.cnf")
    return {k: os.path.join(folder, f) for k, f in
            {"ca": "ca.pem", "other": "other.pem", "cert": "router.pem", "key": "router.key"}.items()}


def test_secure_endpoints_without_certificates_are_refused_by_name(tmp_path):
    with pytest.raises(TransportError, match="listen 'tls/127.0.0.1:7447'.*tls_certificate"):
        SessionSpec(mode="router", listen=("tls/127.0.0.1:7447",))
    with pytest.raises(TransportError, match="connect 'quic/localhost:7447'.*tls_root_ca"):
        SessionSpec(mode="peer", connect=("quic/localhost:7447",))
    with pytest.raises(TransportError, match="tls_root_ca: no such file '/nope/ca.pem'"):
        SessionSpec(mode="peer", connect=("tls/localhost:7447",), tls_root_ca="/nope/ca.pem")
    cert = tmp_path / "c.pem"
    cert.write_text("x")
    with pytest.raises(TransportError, match="give both or neither"):
        SessionSpec(mode="router", listen=("tls/127.0.0.1:7447",), tls_certificate=str(cert))
    with pytest.raises(TransportError, match="tls_mtls"):
        SessionSpec(mode="peer", connect=("tls/localhost:7447",), tls_root_ca=str(cert), tls_mtls=True)


def test_edge_cli_names_a_missing_ca_file(capsys):
    from selfdreamer.edge.cli import main
    rc = main(["--preset", "debug", "--server", "tls/localhost:7447", "--edge-id", "e1",
               "--set", "transport.tls_root_ca=/nope/ca.pem"])
    assert rc == 2
    assert "tls_root_ca: no such file '/nope/ca.pem'" in capsys.readouterr().err


@pytest.mark.slow
def test_cloud_and_edge_through_a_tls_router(tmp_path):
    certs = make_certs(str(tmp_path))
    port, run = free_port(), "tls1"
    ep = f"tls/localhost:{port}"
    procs = Procs(str(tmp_path))
    logdir = str(tmp_path / "cloud")
    try:
        procs.start("router", ["selfdreamer.deploy.router", "--listen", f"tls/127.0.0.1:{port}",
                               "--tls-certificate", certs["cert"], "--tls-private-key", certs["key"],
                               "--deadline", "150"])
        procs.start("cloud", cloud_args(run, logdir, connect=ep, extra=[f"transport.tls_root_ca={certs['ca']}"]))
        good = edge_args(run, ep, "e1", 2, 1, 2, str(tmp_path), extra=[f"transport.tls_root_ca={certs['ca']}"])
        bad = edge_args(run, ep, "e2", 2, 2, 1, str(tmp_path), extra=[f"transport.tls_root_ca={certs['other']}"])
        bad[bad.index("--deadline") + 1] = "12"
        procs.start("edge-good", good)
        procs.start("edge-bad", bad)
        assert procs.wait("edge-good", 120) == 0, procs.tail()       # every chunk acked, over TLS
        assert procs.wait("edge-bad", 60) != 0, procs.tail()         # its deadline passed, nothing acked
        store = ChunkStore(os.path.join(logdir, "store"))
        edges = {e.episode_id.split("-")[0] for e in store.entries()}
        assert edges == {"e1"}, edges
        assert "deadline passed" in procs.log("edge-bad"), procs.log("edge-bad")[-2000:]
    finally:
        procs.close()

"""TLS with a certificate generated in the test, and what a client without it gets."""

from __future__ import annotations

import shutil
import subprocess

import pytest
from conftest import build_model_dir

from client.client import PlannerClient, Unavailable
from server.app import PlanningServer
from server.settings import ServerSettings

START, GOAL = [0.0, 0.0], [20.0, 20.0]


def make_certificates(directory):
    """A throwaway CA and a server certificate for 127.0.0.1 / localhost, signed by it."""
    openssl = shutil.which("openssl")
    if openssl is None:
        pytest.skip("openssl is not installed")

    def run(*args):
        subprocess.run([openssl, *args], check=True, capture_output=True, cwd=directory)

    run(
        "req",
        "-x509",
        "-newkey",
        "rsa:2048",
        "-nodes",
        "-keyout",
        "ca.key",
        "-out",
        "ca.pem",
        "-days",
        "1",
        "-subj",
        "/CN=compdiffuser test CA",
    )
    run("req", "-newkey", "rsa:2048", "-nodes", "-keyout", "server.key", "-out", "server.csr", "-subj", "/CN=localhost")
    (directory / "san.cnf").write_text("subjectAltName=DNS:localhost,IP:127.0.0.1\n")
    run(
        "x509",
        "-req",
        "-in",
        "server.csr",
        "-CA",
        "ca.pem",
        "-CAkey",
        "ca.key",
        "-CAcreateserial",
        "-out",
        "server.pem",
        "-days",
        "1",
        "-extfile",
        "san.cnf",
    )
    return directory / "ca.pem", directory / "server.pem", directory / "server.key"


def test_tls_round_trip_and_plaintext_refused(tmp_path):
    ca, cert, key = make_certificates(tmp_path)
    build_model_dir(tmp_path / "models")
    server = PlanningServer(
        ServerSettings(models=tmp_path / "models", port=0, metrics=False, tls_cert=cert, tls_key=key)
    ).start()
    try:
        with PlannerClient(f"localhost:{server.port}", model="tiny", retries=0, root_certificates=ca) as secure:
            assert secure.plan(START, GOAL, denoise_steps=1).trajectory.shape == (36, 2)
            assert secure.health() == "SERVING"
        plain = PlannerClient(f"localhost:{server.port}", model="tiny", retries=0, timeout=3)
        with plain, pytest.raises(Unavailable):
            plain.plan(START, GOAL, denoise_steps=1)
    finally:
        server.stop(grace=0)


def test_tls_needs_both_files(tmp_path):
    with pytest.raises(ValueError, match="tls_cert and tls_key"):
        ServerSettings(tls_cert=tmp_path / "cert.pem")

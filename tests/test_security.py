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


def openssl_runner(directory):
    """``run(*args)``: the openssl command line in ``directory`` (the test is skipped without openssl)."""
    openssl = shutil.which("openssl")
    if openssl is None:
        pytest.skip("openssl is not installed")

    def run(*args):
        subprocess.run([openssl, *args], check=True, capture_output=True, cwd=directory)

    return run


def make_certificates(directory):
    """A throwaway CA and a server certificate for 127.0.0.1 / localhost, signed by it."""
    run = openssl_runner(directory)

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


def make_client_certificate(directory, ca_name: str = "ca", name: str = "client"):
    """A client certificate signed by ``ca_name``.pem (from ``make_certificates``, or another CA made here)."""
    run = openssl_runner(directory)

    if not (directory / f"{ca_name}.pem").exists():
        run(
            "req",
            "-x509",
            "-newkey",
            "rsa:2048",
            "-nodes",
            "-keyout",
            f"{ca_name}.key",
            "-out",
            f"{ca_name}.pem",
            "-days",
            "1",
            "-subj",
            f"/CN={ca_name}",
        )
    run("req", "-newkey", "rsa:2048", "-nodes", "-keyout", f"{name}.key", "-out", f"{name}.csr", "-subj", f"/CN={name}")
    run(
        "x509",
        "-req",
        "-in",
        f"{name}.csr",
        "-CA",
        f"{ca_name}.pem",
        "-CAkey",
        f"{ca_name}.key",
        "-CAcreateserial",
        "-out",
        f"{name}.pem",
        "-days",
        "1",
    )
    return directory / f"{name}.pem", directory / f"{name}.key"


def test_mutual_tls_refuses_clients_without_a_certificate_from_the_ca(tmp_path):
    ca, cert, key = make_certificates(tmp_path)
    good_cert, good_key = make_client_certificate(tmp_path, "ca", "controller-1")
    rogue_cert, rogue_key = make_client_certificate(tmp_path, "rogue-ca", "intruder")
    build_model_dir(tmp_path / "models")
    with pytest.raises(ValueError, match="tls_client_ca: needs TLS on"):
        ServerSettings(models=tmp_path / "models", tls_client_ca=ca)
    server = PlanningServer(
        ServerSettings(models=tmp_path / "models", port=0, metrics=False, tls_cert=cert, tls_key=key, tls_client_ca=ca)
    ).start()
    try:
        target = f"localhost:{server.port}"
        with PlannerClient(
            target, model="tiny", retries=0, root_certificates=ca, certificate_chain=good_cert, private_key=good_key
        ) as trusted:
            assert trusted.plan(START, GOAL, denoise_steps=1, seed=0).trajectory.shape == (36, 2)
        for extra in ({}, {"certificate_chain": rogue_cert, "private_key": rogue_key}):
            refused = PlannerClient(target, model="tiny", retries=0, timeout=5, root_certificates=ca, **extra)
            with refused, pytest.raises(Unavailable):  # the handshake fails: no RPC reaches the server
                refused.health()
    finally:
        server.stop(grace=0)
    with pytest.raises(ValueError, match="certificate_chain and private_key"):
        PlannerClient("localhost:1", root_certificates=ca, certificate_chain=good_cert)

"""Optional TLS on gRPC: a self-signed certificate for 127.0.0.1; a plaintext client is refused."""

from __future__ import annotations

import datetime
import ipaddress

import grpc
import pytest
from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import NameOID

from service.contract.schemas import PoraRequest
from sim_client.clients import PoraError, PoraGrpcClient, Retry
from tests.api.bodies import pora_body


def _self_signed(tmp_path) -> tuple[bytes, object, object]:
    key = ec.generate_private_key(ec.SECP256R1())
    name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "localhost")])
    now = datetime.datetime.now(datetime.UTC)
    cert = (
        x509.CertificateBuilder()
        .subject_name(name)
        .issuer_name(name)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(minutes=1))
        .not_valid_after(now + datetime.timedelta(days=1))
        .add_extension(
            x509.SubjectAlternativeName([x509.DNSName("localhost"), x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]),
            critical=False,
        )
        .add_extension(x509.BasicConstraints(ca=True, path_length=None), critical=True)
        .sign(key, hashes.SHA256())
    )
    pem = cert.public_bytes(serialization.Encoding.PEM)
    cert_file, key_file = tmp_path / "cert.pem", tmp_path / "key.pem"
    cert_file.write_bytes(pem)
    key_file.write_bytes(
        key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption())
    )
    return pem, cert_file, key_file


def test_grpc_over_tls(make_server, tmp_path) -> None:
    pem, cert_file, key_file = _self_signed(tmp_path)
    srv = make_server(tls_cert=cert_file, tls_key=key_file)
    req = PoraRequest.model_validate(pora_body(1))
    with PoraGrpcClient(srv.ports.grpc_target, root_cert=pem) as g:
        assert g.pora(req).results[0].id == "c0"
    with PoraGrpcClient(srv.ports.grpc_target, retry=Retry(retries=0), timeout_s=5) as plain:
        with pytest.raises(PoraError) as err:
            plain.pora(req)
        assert err.value.status == grpc.StatusCode.UNAVAILABLE.name

"""TLS options on both transports: a private CA, server certificates for localhost, mutual TLS."""

from __future__ import annotations

import sys
from pathlib import Path as _Path

# helpers shared with test_client_grpc.py (works with any pytest import mode)
sys.path.insert(0, str(_Path(__file__).resolve().parent))

import asyncio
import datetime as dt
import http.server
import ipaddress
import json
import ssl
import threading

import grpc
import pytest

from crt6d.client import ConnectError, GrpcClient, NO_RETRY, RestClient, TLSConfig, Unavailable

x509 = pytest.importorskip("cryptography.x509")
from cryptography.hazmat.primitives import hashes, serialization  # noqa: E402
from cryptography.hazmat.primitives.asymmetric import ec  # noqa: E402
from cryptography.x509.oid import NameOID  # noqa: E402


def _cert(subject: str, issuer_key, issuer_name, key, *, ca: bool = False, san: bool = False):
    now = dt.datetime.now(dt.timezone.utc)
    b = (
        x509.CertificateBuilder()
        .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, subject)]))
        .issuer_name(issuer_name or x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, subject)]))
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - dt.timedelta(minutes=5))
        .not_valid_after(now + dt.timedelta(days=1))
        .add_extension(x509.BasicConstraints(ca=ca, path_length=None), critical=True)
    )
    if san:
        b = b.add_extension(
            x509.SubjectAlternativeName([x509.DNSName("localhost"), x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]),
            critical=False,
        )
    return b.sign(issuer_key, hashes.SHA256())


def _pem_key(key) -> bytes:
    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption())


@pytest.fixture(scope="module")
def pki(tmp_path_factory):
    d = tmp_path_factory.mktemp("pki")
    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca = _cert("crt6d test CA", ca_key, None, ca_key, ca=True)
    out = {"ca": ca.public_bytes(serialization.Encoding.PEM)}
    for name, san in (("server", True), ("client", False)):
        key = ec.generate_private_key(ec.SECP256R1())
        cert = _cert(f"crt6d {name}", ca_key, ca.subject, key, san=san)
        out[f"{name}_cert"] = cert.public_bytes(serialization.Encoding.PEM)
        out[f"{name}_key"] = _pem_key(key)
        (d / f"{name}.pem").write_bytes(out[f"{name}_cert"])
        (d / f"{name}.key").write_bytes(out[f"{name}_key"])
    (d / "ca.pem").write_bytes(out["ca"])
    out["dir"] = d
    return out


# ------------------------------------------------------------------------------------------------ gRPC
@pytest.fixture(scope="module")
def grpc_tls_server(pki):
    from test_client_grpc import FakeServicer

    from crt6d.proto.crt6d.v1 import pose_service_pb2_grpc as pb_grpc

    started, stop = threading.Event(), threading.Event()
    state: dict = {}

    async def run() -> None:
        server = grpc.aio.server()
        pb_grpc.add_PoseEstimatorServicer_to_server(FakeServicer(), server)
        creds = grpc.ssl_server_credentials([(pki["server_key"], pki["server_cert"])], root_certificates=pki["ca"],
                                            require_client_auth=True)  # fmt: skip
        state["port"] = server.add_secure_port("127.0.0.1:0", creds)
        await server.start()
        started.set()
        while not stop.is_set():
            await asyncio.sleep(0.05)
        await server.stop(0)

    th = threading.Thread(target=lambda: asyncio.run(run()), daemon=True)
    th.start()
    assert started.wait(10)
    yield state["port"]
    stop.set()
    th.join(10)


def test_grpc_mutual_tls(pki, grpc_tls_server):
    d = pki["dir"]
    tls = TLSConfig(root_certs=d / "ca.pem", client_cert=d / "client.pem", client_key=d / "client.key")
    with GrpcClient(f"grpcs://localhost:{grpc_tls_server}", tls=tls) as c:
        assert c.list_objects(timeout=10).objects[0].name == "ape"
    # bytes work as well as paths; server_name overrides the checked name when dialling an IP
    tls = TLSConfig(root_certs=pki["ca"], client_cert=pki["client_cert"], client_key=pki["client_key"],
                    server_name="localhost")  # fmt: skip
    with GrpcClient(f"127.0.0.1:{grpc_tls_server}", tls=tls) as c:
        assert c.list_objects(timeout=10).objects
    # without a client certificate the handshake fails -> UNAVAILABLE
    with GrpcClient(f"grpcs://localhost:{grpc_tls_server}", tls=TLSConfig(root_certs=pki["ca"]), retry=NO_RETRY) as c:
        with pytest.raises(Unavailable):
            c.list_objects(timeout=5)
    with pytest.raises(ValueError):
        GrpcClient("grpcs://localhost:1", tls=TLSConfig(insecure=True))


# ------------------------------------------------------------------------------------------------ REST
class _Handler(http.server.BaseHTTPRequestHandler):
    def log_message(self, *a):
        pass

    def do_GET(self):
        peer = self.connection.getpeercert()
        body = json.dumps({"objects": [{"obj_id": 1, "name": "ape" if peer else "anon", "diameter": 1.0,
                                        "bbox_min": [0, 0, 0], "bbox_size": [1, 1, 1]}]}).encode()  # fmt: skip
        self.send_response(200)
        self.send_header("content-type", "application/json")
        self.send_header("content-length", str(len(body)))
        self.end_headers()
        self.wfile.write(body)


@pytest.fixture(scope="module")
def https_server(pki):
    d = pki["dir"]
    ctx = ssl.create_default_context(ssl.Purpose.CLIENT_AUTH)
    ctx.load_cert_chain(d / "server.pem", d / "server.key")
    ctx.load_verify_locations(d / "ca.pem")
    ctx.verify_mode = ssl.CERT_OPTIONAL
    srv = http.server.ThreadingHTTPServer(("127.0.0.1", 0), _Handler)
    srv.socket = ctx.wrap_socket(srv.socket, server_side=True)
    th = threading.Thread(target=srv.serve_forever, daemon=True)
    th.start()
    yield srv.server_address[1]
    srv.shutdown()
    srv.server_close()


def test_rest_tls_options(pki, https_server):
    d = pki["dir"]
    url = f"https://localhost:{https_server}"
    tls = TLSConfig(root_certs=d / "ca.pem", client_cert=pki["client_cert"], client_key=pki["client_key"])
    with RestClient(url, tls=tls) as c:
        assert c.list_objects().objects[0].name == "ape"  # the server saw our client certificate
    with RestClient(url, tls=TLSConfig(root_certs=pki["ca"])) as c:
        assert c.list_objects().objects[0].name == "anon"
    with RestClient(url, tls=TLSConfig(insecure=True)) as c:
        assert c.list_objects().objects
    with RestClient(url, retry=NO_RETRY) as c, pytest.raises(ConnectError):  # system roots do not know our CA
        c.list_objects()

"""Test credentials and configs for deploy/router-prod.json5.

This module builds a throw-away PKI: a self-signed CA, the router's certificate, and one client
certificate per identity. It writes the user/password dictionary and a copy of the prod router config
whose /etc/socnav/ paths point at them. It also builds client configs like deploy/client-prod.json5.
Everything stays on 127.0.0.1, and nothing is written outside the test's tmp directory.
"""

from __future__ import annotations

import datetime
import ipaddress
import json
import os
import signal
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

DEPLOY = Path(__file__).resolve().parents[1] / "deploy"
PROD = DEPLOY / "router-prod.json5"
DEV = DEPLOY / "router-dev.json5"
PLACEHOLDER = "/etc/socnav/"

# The example roster of router-prod.json5.
ROBOTS = ("robotA", "robotB")
IDENTITIES = (*ROBOTS, "aggregator-1", "worker-1", "exporter", "dashboard")


@dataclass(frozen=True)
class Pki:
    root: Path  # stands in for /etc/socnav/

    @property
    def ca(self) -> Path:
        return self.root / "tls" / "ca.pem"

    def cert(self, name: str) -> Path:
        return self.root / "tls" / f"{name}.pem"

    def key(self, name: str) -> Path:
        return self.root / "tls" / f"{name}.key"

    @staticmethod
    def password(name: str) -> str:
        return f"pw-{name}-0123456789"


def _pem_key(key: Any) -> bytes:
    from cryptography.hazmat.primitives import serialization

    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption())


def _ca(name: str) -> tuple[Any, Any]:
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import NameOID

    now = datetime.datetime.now(datetime.UTC)
    key = ec.generate_private_key(ec.SECP256R1())
    subject = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)])
    cert = (x509.CertificateBuilder().subject_name(subject).issuer_name(subject).public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(now - datetime.timedelta(minutes=5)).not_valid_after(now + datetime.timedelta(days=1))
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True,
                                         content_commitment=False, key_encipherment=False, data_encipherment=False,
                                         key_agreement=False, encipher_only=False, decipher_only=False), critical=True)
            .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
            .sign(key, hashes.SHA256()))
    return key, cert


def _leaf(ca_key: Any, ca_cert: Any, cn: str, *, server: bool) -> tuple[bytes, bytes]:
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    now = datetime.datetime.now(datetime.UTC)
    key = ec.generate_private_key(ec.SECP256R1())
    usages = [ExtendedKeyUsageOID.CLIENT_AUTH] + ([ExtendedKeyUsageOID.SERVER_AUTH] if server else [])
    names: list[x509.GeneralName] = [x509.DNSName(cn)]
    if server:
        names += [x509.DNSName("localhost"), x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]
    cert = (x509.CertificateBuilder().subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, cn)]))
            .issuer_name(ca_cert.subject).public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(now - datetime.timedelta(minutes=5)).not_valid_after(now + datetime.timedelta(days=1))
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()), critical=False)
            .add_extension(x509.ExtendedKeyUsage(usages), critical=False)
            .add_extension(x509.SubjectAlternativeName(names), critical=False)
            .sign(ca_key, hashes.SHA256()))
    return _pem_key(key), cert.public_bytes(serialization.Encoding.PEM)


def _with_cryptography(pki: Pki, identities: tuple[str, ...], ca_name: str) -> None:
    from cryptography.hazmat.primitives import serialization

    ca_key, ca_cert = _ca(ca_name)
    pki.ca.write_bytes(ca_cert.public_bytes(serialization.Encoding.PEM))
    for name, server in (("router", True), *((i, False) for i in identities)):
        key, cert = _leaf(ca_key, ca_cert, "router-1" if name == "router" else name, server=server)
        pki.key(name).write_bytes(key)
        pki.cert(name).write_bytes(cert)


def _with_openssl(pki: Pki, identities: tuple[str, ...], ca_name: str) -> None:
    """The same PKI with the openssl command (the recipe of deploy/README.md)."""
    tls = pki.root / "tls"
    ec = ["-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256", "-nodes"]

    def run(*args: str) -> None:
        subprocess.run(["openssl", *args], check=True, capture_output=True, cwd=tls)

    run("req", "-x509", "-new", *ec, "-keyout", "ca.key", "-out", "ca.pem", "-days", "1", "-subj", f"/CN={ca_name}",
        "-addext", "basicConstraints=critical,CA:true", "-addext", "keyUsage=critical,keyCertSign,cRLSign")
    for name, server in (("router", True), *((i, False) for i in identities)):
        cn = "router-1" if name == "router" else name
        san = f"DNS:{cn},DNS:localhost,IP:127.0.0.1" if server else f"DNS:{cn}"
        usage = "serverAuth,clientAuth" if server else "clientAuth"
        (tls / f"{name}.ext").write_text(f"subjectAltName={san}\nextendedKeyUsage={usage}\nbasicConstraints=CA:false\n")
        run("req", "-new", *ec, "-keyout", f"{name}.key", "-out", f"{name}.csr", "-subj", f"/CN={cn}")
        run("x509", "-req", "-in", f"{name}.csr", "-CA", "ca.pem", "-CAkey", "ca.key", "-CAcreateserial", "-days", "1",
            "-out", f"{name}.pem", "-extfile", f"{name}.ext")


def pki_backend() -> str | None:
    """"cryptography" if the package is installed, else "openssl" if the command is, else None.
    SOCNAV_TEST_PKI=openssl forces the command."""
    import importlib.util
    import shutil

    if os.environ.get("SOCNAV_TEST_PKI") != "openssl" and importlib.util.find_spec("cryptography") is not None:
        return "cryptography"
    return "openssl" if shutil.which("openssl") else None


def make_pki(root: Path, identities: tuple[str, ...] = IDENTITIES, *, ca_name: str = "socnav-test-ca") -> Pki:
    """Write a CA, the router's certificate (CN router-1, SAN localhost and 127.0.0.1), a certificate per
    identity, and auth/users.txt with a password per identity."""
    import pytest

    backend = pki_backend()
    if backend is None:
        pytest.skip("needs the cryptography package or the openssl command to make test certificates")
    pki = Pki(root)
    (root / "tls").mkdir(parents=True, exist_ok=True)
    (root / "auth").mkdir(parents=True, exist_ok=True)
    (_with_cryptography if backend == "cryptography" else _with_openssl)(pki, identities, ca_name)
    for name in ("router", *identities):
        os.chmod(pki.key(name), 0o600)
    users = root / "auth" / "users.txt"
    users.write_text("".join(f"{i}:{pki.password(i)}\n" for i in identities))
    os.chmod(users, 0o600)
    return pki


def prod_config_file(pki: Pki, dest: Path | None = None) -> Path:
    """deploy/router-prod.json5 with its /etc/socnav/ placeholders pointing at `pki`."""
    text = PROD.read_text()
    assert PLACEHOLDER in text
    dest = dest or pki.root / "router-prod.json5"
    dest.write_text(text.replace(PLACEHOLDER, f"{pki.root}/"))
    return dest


def open_router(config_file: Path, listen: str) -> Any:
    """An in-process router from a config file, listening on `listen` instead of the file's endpoints."""
    import zenoh

    cfg = zenoh.Config.from_file(str(config_file))
    cfg.insert_json5("listen/endpoints", json.dumps([listen]))
    return zenoh.open(cfg)


def client_config(pki: Pki, port: int, *, cert: str | None, user: str | None, password: str | None = None,
                  ca: Path | None = None, proto: str = "tls", timeout_ms: int = 1500) -> dict[str, Any]:
    """What deploy/client-prod.json5 becomes for one identity (cert=None: no client certificate,
    user=None: no user/password)."""
    tls: dict[str, Any] = {"root_ca_certificate": str(ca or pki.ca), "verify_name_on_connect": True}
    if cert is not None:
        tls.update(enable_mtls=True, connect_private_key=str(pki.key(cert)), connect_certificate=str(pki.cert(cert)))
    cfg: dict[str, Any] = {
        "mode": "client",
        "connect": {"endpoints": [f"{proto}/127.0.0.1:{port}"], "timeout_ms": timeout_ms},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {"link": {"tls": tls}},
    }
    if user is not None:
        cfg["transport"]["auth"] = {"usrpwd": {"user": user, "password": password or pki.password(user)}}
    return cfg


def client_config_file(pki: Pki, port: int, ident: str, dest: Path) -> Path:
    dest.write_text(json.dumps(client_config(pki, port, cert=ident, user=ident), indent=1))
    os.chmod(dest, 0o600)
    return dest


def open_client(pki: Pki, port: int, ident: str | None = None, **kw: Any) -> Any:
    """A client session as `ident` (its certificate and password) unless `kw` overrides cert/user/password."""
    import zenoh

    kw.setdefault("cert", ident)
    kw.setdefault("user", ident)
    return zenoh.open(zenoh.Config.from_json5(json.dumps(client_config(pki, port, **kw))))


def spawn_cli(*args: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "socnav_stream.cli", *args], stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, start_new_session=True)


def stop(proc: subprocess.Popen) -> str:
    """SIGTERM the process group that `spawn_cli` started (SIGKILL after 15 s); return its stderr."""
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(15)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(10)
    return proc.stderr.read().decode(errors="replace") if proc.stderr else ""

"""TLS for a run's bus across hosts: a run certificate authority, the router's certificate, a client
certificate per process (mutual TLS), made per run with the ``cryptography`` package.

``run_tls(hosts, users)`` makes them in memory: a fresh run CA (ECDSA P-256, self-signed,
``CA:TRUE, pathlen:0``), a server certificate for the router whose subject alternative names are
the ``hosts`` the processes connect to (IP addresses as ``iPAddress``, names as ``dNSName``), and one
client certificate per user (its common name is the user). Every certificate lasts ``valid_days``
from a minute ago. The CA's private key is never written anywhere: once the run's certificates are
issued nobody can mint another one, so a copy of the run's files that lacks a process's key cannot
join. Zenoh's ``transport/link/tls`` reads PEM, from a file or base64 inline
(``*_base64``): a process's certificate and key travel inline in its own credentials file
(testbed/bus/credentials.py), the router's in ``tls-router.json`` (``router_settings``).

Zenoh 1.10's settings (checked against the installed version's config schema):
``root_ca_certificate`` (what a peer's certificate must chain to), ``listen_certificate`` /
``listen_private_key`` (the router's), ``enable_mtls`` (the router asks for and checks a client
certificate), ``connect_certificate`` / ``connect_private_key`` (a client's),
``verify_name_on_connect`` (the client checks the router's name against its certificate's SAN).
"""

from __future__ import annotations

import base64
import datetime as dt
import ipaddress
from dataclasses import dataclass

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

VALID_DAYS = 7


@dataclass(frozen=True)
class Pair:
    """A certificate and its private key, PEM."""

    cert_pem: bytes
    key_pem: bytes


@dataclass(frozen=True)
class RunTls:
    """A run's CA certificate (PEM; its key is gone), the router's pair and one client pair per user."""

    ca_pem: bytes
    router: Pair
    clients: dict[str, Pair]


def _key() -> ec.EllipticCurvePrivateKey:
    return ec.generate_private_key(ec.SECP256R1())


def _pem_key(key: ec.EllipticCurvePrivateKey) -> bytes:
    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption())


def _name(common: str, run_id: str) -> x509.Name:
    return x509.Name([x509.NameAttribute(NameOID.ORGANIZATION_NAME, "v2x-testbed"),
                      x509.NameAttribute(NameOID.ORGANIZATIONAL_UNIT_NAME, f"run {run_id}"[:64]),
                      x509.NameAttribute(NameOID.COMMON_NAME, common[:64])])


def _san(hosts: list[str]) -> x509.SubjectAlternativeName:
    names: list[x509.GeneralName] = []
    for h in hosts:
        try:
            names.append(x509.IPAddress(ipaddress.ip_address(h)))
        except ValueError:
            names.append(x509.DNSName(h))
    return x509.SubjectAlternativeName(names)


def _issue(subject: x509.Name, key, issuer: x509.Name, ca_key, *, days: float, ca: bool = False,
           server_hosts: list[str] | None = None, client: bool = False) -> bytes:
    now = dt.datetime.now(dt.timezone.utc) - dt.timedelta(minutes=1)
    b = (x509.CertificateBuilder().subject_name(subject).issuer_name(issuer).public_key(key.public_key())
         .serial_number(x509.random_serial_number()).not_valid_before(now)
         .not_valid_after(now + dt.timedelta(days=days))
         .add_extension(x509.BasicConstraints(ca=ca, path_length=0 if ca else None), critical=True)
         .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False))
    if ca:
        b = b.add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True,
                                          content_commitment=False, key_encipherment=False, data_encipherment=False,
                                          key_agreement=False, encipher_only=False, decipher_only=False),
                            critical=True)
    else:
        b = b.add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=False, crl_sign=False,
                                          content_commitment=False, key_encipherment=False, data_encipherment=False,
                                          key_agreement=True, encipher_only=False, decipher_only=False),
                            critical=True)
        b = b.add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()), critical=False)
        usage = [ExtendedKeyUsageOID.SERVER_AUTH] if server_hosts else []
        usage += [ExtendedKeyUsageOID.CLIENT_AUTH] if client else []
        if usage:  # a beacon-signing certificate (testbed/bus/pki.py) has none
            b = b.add_extension(x509.ExtendedKeyUsage(usage), critical=False)
        if server_hosts:
            b = b.add_extension(_san(server_hosts), critical=False)
    return b.sign(ca_key, hashes.SHA256()).public_bytes(serialization.Encoding.PEM)


def run_tls(run_id: str, hosts: list[str], users: list[str], *, valid_days: float = VALID_DAYS) -> RunTls:
    """A fresh run CA, the router's certificate for ``hosts`` (its SAN) and a client certificate per
    user (its CN). The router's certificate is also a client one, so routers of several sites can
    connect to each other with it."""
    if not hosts:
        raise ValueError("TLS needs the router's address(es) or host name(s) for its certificate")
    ca_key = _key()
    ca_name = _name(f"v2x-testbed run CA {run_id}", run_id)
    ca_pem = _issue(ca_name, ca_key, ca_name, ca_key, days=valid_days, ca=True)
    rkey = _key()
    router = Pair(_issue(_name("router", run_id), rkey, ca_name, ca_key, days=valid_days, server_hosts=list(hosts),
                         client=True), _pem_key(rkey))
    clients = {}
    for u in users:
        k = _key()
        clients[u] = Pair(_issue(_name(u, run_id), k, ca_name, ca_key, days=valid_days, client=True), _pem_key(k))
    return RunTls(ca_pem, router, clients)


def _b64(pem: bytes) -> str:
    return base64.b64encode(pem).decode("ascii")


def client_settings(ca_pem: bytes, pair: Pair | None) -> dict:
    """A client's ``transport/link/tls`` (PEM inline): trust only the run CA, check the router's name,
    present ``pair`` (mutual TLS)."""
    out = {"root_ca_certificate_base64": _b64(ca_pem), "verify_name_on_connect": True}
    if pair is not None:
        # enable_mtls on a client: present the connect certificate (Zenoh sends none without it)
        out.update(connect_certificate_base64=_b64(pair.cert_pem), connect_private_key_base64=_b64(pair.key_pem),
                   enable_mtls=True)
    return out


def router_settings(t: RunTls, *, mtls: bool = True) -> dict:
    """The router's ``transport/link/tls``: its certificate for listening (and for connecting to
    another site's router), the run CA, and ``enable_mtls``: a client without a certificate of the
    run CA is refused at the handshake."""
    return {"root_ca_certificate_base64": _b64(t.ca_pem),
            "listen_certificate_base64": _b64(t.router.cert_pem),
            "listen_private_key_base64": _b64(t.router.key_pem),
            "connect_certificate_base64": _b64(t.router.cert_pem),
            "connect_private_key_base64": _b64(t.router.key_pem),
            "enable_mtls": bool(mtls), "verify_name_on_connect": True}


SETTINGS_KEYS = frozenset({"root_ca_certificate_base64", "listen_certificate_base64", "listen_private_key_base64",
                           "connect_certificate_base64", "connect_private_key_base64", "enable_mtls",
                           "verify_name_on_connect", "root_ca_certificate", "listen_certificate",
                           "listen_private_key", "connect_certificate", "connect_private_key"})


def check_settings(obj, where: str) -> dict:
    """``obj`` if it is a dict of known ``transport/link/tls`` keys, else ValueError naming ``where``
    (never a key's value)."""
    if not isinstance(obj, dict):
        raise ValueError(f"{where}: 'tls' must be an object")
    unknown = sorted(set(obj) - SETTINGS_KEYS)
    if unknown:
        raise ValueError(f"{where}: unknown TLS setting(s) {unknown}; allowed {sorted(SETTINGS_KEYS)}")
    return obj


# the certificate helpers other per-run PKIs build on (testbed/bus/pki.py: the beacon-signing CA)
new_key, pem_key, subject_name, issue_certificate = _key, _pem_key, _name, _issue

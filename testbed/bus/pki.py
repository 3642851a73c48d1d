"""Signed beacons (issue #17 item 2): a run certificate authority, one ECDSA P-256 key pair and a
short-lived certificate per vehicle (as IEEE 1609.2 uses), signing and verification with a
freshness window and replay detection.

* ``run_pki(run_id, vehicle_ids)`` makes, in memory, a fresh signing CA (ECDSA P-256, X.509, its
  private key never written: once the run's certificates exist nobody can issue another) and per
  vehicle a key pair and a certificate (CN = the vehicle id, ``digital_signature`` only) valid from
  a minute ago for ``valid_s`` (default: a day; the launcher gives the run's wall-clock limit plus
  an hour). The certificates are X.509 rather than 1609.2's own format: the ``cryptography``
  package reads and checks them, and nothing else in the run needs 1609.2's encoding.
* ``write_signing_files(folder, pki, users)``: into the run's secrets folder (0600, exclusive),
  ``signing-<user>.json`` per process: the CA certificate and *every* vehicle's certificate (what a
  receiver needs to verify: the equivalent of 1609.2's certificate digest lookup, distributed
  before the run) and, for a vehicle, its own private key only. A process gets the path of its
  file in ``TESTBED_SIGNING_KEYS`` (``ENV_VAR``), never on a command line.
* ``Signer.sign(beacon)`` -> ``(signer, signature)``: the signature (DER, ECDSA with SHA-256) over
  ``messages.beacon_signed_bytes(beacon, signer)``: the beacon's canonical JSON with its signer id
  (its sender, sequence number and generation time are part of the beacon).
* ``Verifier``: loads the certificates (each checked against the CA: signature, validity, CN),
  then ``check(beacon, auth, now_s)`` gives ``None`` (accepted) or the reason it is dropped,
  counted in ``counts``: ``unsigned``, ``unknown_signer`` (no certificate of the run CA for the
  signer, or the signer is not the sender), ``expired`` (the signer's certificate is past its
  validity, or the beacon's generation time is outside the freshness window), ``replayed`` (this
  (sender, sequence) was accepted already), ``bad_signature``. ``check_signature`` is the
  stateless part (no window, no replay), which the channel uses before it keeps a beacon.

The freshness window is measured on the run's clock (simulated time in lockstep, the run's clock
``now - t0`` in real time), not on the wall clock: a beacon is *expired* when it is older than
the receiver's V2X timeout (``V2XParams.timeout_s``) when it is checked, the age past which
``vehicles.perception.v2x_estimate`` ignores a beacon anyway, so dropping it cannot change a
number; or when it is more than ``FUTURE_TOLERANCE_S`` (plus a step) younger than the receiver's
clock. The replay memory holds only the (sender, sequence) pairs inside the window; it is kept
and pruned per sender, so one sender's checks never depend on another's.

``check`` is ``precheck`` (unsigned, unknown signer, window: no cryptography) then ``finish``
(replay, signature). A vehicle that verifies on demand (``security.verify: on_demand``,
testbed/procs/ondemand.py) prechecks every beacon as it comes in and finishes, in arrival order,
only the beacons of the senders its controller reads.
"""

from __future__ import annotations

import base64
import json
import os
import time
from dataclasses import dataclass
from pathlib import Path

from cryptography import x509
from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import NameOID

from testbed.bus.tls import issue_certificate, new_key, pem_key, subject_name

ENV_VAR = "TESTBED_SIGNING_KEYS"  # the path of a process's own signing file
FILE_FORMAT = "v2x-testbed signing 1"
VALID_S = 24 * 3600.0  # default certificate lifetime
FUTURE_TOLERANCE_S = 0.05  # a beacon may be this much (plus one step) ahead of the receiver's clock
DEFAULT_WINDOW_S = 0.5  # the freshness window of a receiver without V2X parameters (V2XParams' default)
REASONS = ("unsigned", "bad_signature", "unknown_signer", "expired", "replayed")
_ECDSA = ec.ECDSA(hashes.SHA256())


class SigningError(ValueError):
    """A signing file that cannot be used (missing, malformed, a certificate not of the run CA)."""


def signing_file(folder: Path, user: str) -> Path:
    return Path(folder) / f"signing-{user}.json"


@dataclass(frozen=True)
class RunPki:
    """A run's signing CA certificate (PEM; its key is gone), per vehicle its certificate and key (PEM)."""

    ca_pem: bytes
    certs: dict[str, bytes]
    keys: dict[str, bytes]


def run_pki(run_id: str, vehicle_ids, *, valid_s: float = VALID_S) -> RunPki:
    """A fresh signing CA and, per vehicle, a P-256 key pair and a certificate valid for ``valid_s``."""
    days = valid_s / 86400.0
    ca_key = new_key()
    ca_name = subject_name(f"v2x-testbed signing CA {run_id}", run_id)
    ca_pem = issue_certificate(ca_name, ca_key, ca_name, ca_key, days=days, ca=True)
    certs, keys = {}, {}
    for vid in vehicle_ids:
        k = new_key()
        certs[vid] = issue_certificate(subject_name(vid, run_id), k, ca_name, ca_key, days=days)
        keys[vid] = pem_key(k)
    return RunPki(ca_pem, certs, keys)


def signing_document(pki: RunPki, user: str) -> dict:
    """What process ``user`` gets: the CA, every vehicle's certificate, and its own key if it is one."""
    doc = {"format": FILE_FORMAT, "user": user, "ca_pem": pki.ca_pem.decode("ascii"),
           "certs": {vid: pem.decode("ascii") for vid, pem in pki.certs.items()}}
    if user in pki.keys:
        doc["key_pem"] = pki.keys[user].decode("ascii")
    return doc


def write_signing_files(folder: Path, pki: RunPki, users, *, file_mode: int = 0o600) -> dict[str, Path]:
    """``signing-<user>.json`` per user into ``folder`` (created 0700 if missing; files exclusive)."""
    from testbed.bus.credentials import write_private

    folder = Path(folder)
    folder.mkdir(mode=0o700, parents=True, exist_ok=True)
    os.chmod(folder, 0o700)
    out = {}
    for u in users:
        path = signing_file(folder, u)
        write_private(path, json.dumps(signing_document(pki, u)) + "\n", file_mode)
        out[u] = path
    return out


def read_signing(path) -> dict:
    """A signing file's document; SigningError naming the file (never a key)."""
    try:
        doc = json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise SigningError(f"signing file {path}: not readable ({type(exc).__name__})") from None
    if not isinstance(doc, dict) or doc.get("format") != FILE_FORMAT or not isinstance(doc.get("certs"), dict) \
            or not isinstance(doc.get("ca_pem"), str):
        raise SigningError(f"signing file {path}: not a {FILE_FORMAT!r} file")
    return doc


def from_environment(environ=os.environ) -> dict | None:
    """The document of the file ``$TESTBED_SIGNING_KEYS`` names, or None when it is unset."""
    path = environ.get(ENV_VAR)
    return None if not path else read_signing(path)


def _b64(sig: bytes) -> str:
    return base64.b64encode(sig).decode("ascii")


class Signer:
    """Signs the beacons of one vehicle with its private key."""

    def __init__(self, signer_id: str, key_pem: bytes | str) -> None:
        key = serialization.load_pem_private_key(key_pem.encode() if isinstance(key_pem, str) else key_pem, None)
        if not isinstance(key, ec.EllipticCurvePrivateKey) or key.curve.name != "secp256r1":
            raise SigningError("a signing key must be ECDSA P-256")
        self.id = signer_id
        self._key = key

    @classmethod
    def from_document(cls, doc: dict, vehicle_id: str) -> Signer:
        if doc.get("user") != vehicle_id or not isinstance(doc.get("key_pem"), str):
            raise SigningError(f"the signing file holds no private key of {vehicle_id!r}")
        return cls(vehicle_id, doc["key_pem"])

    def sign_bytes(self, data: bytes) -> bytes:
        return self._key.sign(data, _ECDSA)

    def sign(self, beacon) -> tuple[str, bytes]:
        """``(signer, signature)`` of ``beacon`` (``messages.beacon_signed_bytes``)."""
        from testbed.bus.messages import beacon_signed_bytes

        return self.id, self.sign_bytes(beacon_signed_bytes(beacon, self.id))


@dataclass(frozen=True)
class _Cert:
    key: ec.EllipticCurvePublicKey
    not_after_unix_s: float


def load_certs(doc: dict, *, now_unix_s: float | None = None) -> tuple[dict[str, _Cert], list[str]]:
    """The vehicles' public keys whose certificates check against the document's CA (issuer,
    signature, CN = the id, within validity at ``now_unix_s``), and the ids refused, with why."""
    now = time.time() if now_unix_s is None else now_unix_s
    try:
        ca = x509.load_pem_x509_certificate(doc["ca_pem"].encode("ascii"))
    except (ValueError, UnicodeError) as exc:
        raise SigningError(f"the signing CA certificate does not load ({type(exc).__name__})") from None
    ca_key = ca.public_key()
    good, refused = {}, []
    for vid, pem in doc["certs"].items():
        try:
            cert = x509.load_pem_x509_certificate(str(pem).encode("ascii"))
            ca_key.verify(cert.signature, cert.tbs_certificate_bytes, ec.ECDSA(cert.signature_hash_algorithm))
            if cert.issuer != ca.subject:
                raise ValueError("issuer")
            cn = cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)
            if not cn or cn[0].value != vid:
                raise ValueError("common name")
            key = cert.public_key()
            if not isinstance(key, ec.EllipticCurvePublicKey) or key.curve.name != "secp256r1":
                raise ValueError("not P-256")
            before, after = cert.not_valid_before_utc.timestamp(), cert.not_valid_after_utc.timestamp()
            if not before <= now <= after:
                raise ValueError("outside its validity")
        except (ValueError, TypeError, InvalidSignature, UnicodeError) as exc:
            refused.append(f"{vid}: {exc or type(exc).__name__}")
            continue
        good[vid] = _Cert(key, after)
    return good, refused


class Verifier:
    """A receiver's verification of beacons: certificates, signature, freshness window, replays.

    ``window_s``: the freshness window (the receiver's V2X timeout); ``step_s``: the run's step
    (the future tolerance is one step plus ``FUTURE_TOLERANCE_S``). ``counts``: ``verified`` and
    one count per reason of ``REASONS``.
    """

    def __init__(self, certs: dict[str, _Cert], *, window_s: float = DEFAULT_WINDOW_S, step_s: float = 0.1,
                 wall=time.time) -> None:
        self.certs = certs
        self.window_s = float(window_s)
        self.future_s = float(step_s) + FUTURE_TOLERANCE_S
        self.wall = wall
        self.counts = {"verified": 0, **{r: 0 for r in REASONS}}
        self.accepted: dict[str, dict[int, float]] = {}  # per sender: seq -> generation time, inside the window
        self._pruned_at: dict[str, float] = {}  # per sender: when its replay memory was last pruned

    @classmethod
    def from_document(cls, doc: dict, **kw) -> Verifier:
        certs, _ = load_certs(doc)
        return cls(certs, **kw)

    def _drop(self, reason: str) -> str:
        self.counts[reason] += 1
        return reason

    def check_signature(self, beacon, auth) -> str | None:
        """Stateless: None if ``beacon`` carries a valid signature of its sender's certificate, else the
        reason (not counted: ``check`` counts; the channel counts its own)."""
        from testbed.bus.messages import beacon_signed_bytes

        if auth is None:
            return "unsigned"
        signer, sig = auth
        cert = self.certs.get(signer)
        if cert is None or signer != beacon.sender:
            return "unknown_signer"
        if self.wall() > cert.not_after_unix_s:
            return "expired"
        try:
            cert.key.verify(sig, beacon_signed_bytes(beacon, signer), _ECDSA)
        except (InvalidSignature, ValueError):
            return "bad_signature"
        return None

    def check(self, beacon, auth, now_s: float) -> str | None:
        """None if ``beacon`` is accepted at the receiver's run-clock time ``now_s`` (and remembered
        against replays), else the reason it is dropped (counted): ``precheck`` then ``finish``."""
        reason = self.precheck(beacon, auth, now_s)
        return reason if reason is not None else self.finish(beacon, auth, now_s)

    def precheck(self, beacon, auth, now_s: float) -> str | None:
        """The stateless, cheap part of ``check`` at ``now_s`` (counted): ``unsigned``,
        ``unknown_signer``, ``expired`` (the freshness window). A receiver that verifies on demand
        runs it on every beacon as it comes in, and ``finish`` later, only on what it reads."""
        if auth is None:
            return self._drop("unsigned")
        signer = auth[0]
        if signer != beacon.sender or signer not in self.certs:
            return self._drop("unknown_signer")
        age = now_s - beacon.gen_time_s
        if age > self.window_s + 1e-9 or -age > self.future_s:
            return self._drop("expired")
        return None

    def finish(self, beacon, auth, now_s: float) -> str | None:
        """The rest of ``check`` of a beacon that passed ``precheck`` at ``now_s`` (its arrival):
        ``replayed`` (against this sender's accepted beacons), then the signature (counted). Its
        outcome depends only on the earlier ``finish`` calls for the same sender (the replay memory
        is kept and pruned per sender), so a receiver may finish one sender's beacons later than
        another's, in their arrival order, and get what ``check`` on arrival gives."""
        seen = self.accepted.get(beacon.sender)
        if seen is not None and beacon.seq in seen:
            return self._drop("replayed")
        reason = self.check_signature(beacon, auth)
        if reason is not None:
            return self._drop(reason)
        self.counts["verified"] += 1
        if seen is None:
            seen = self.accepted[beacon.sender] = {}
        seen[beacon.seq] = beacon.gen_time_s
        if now_s - self._pruned_at.get(beacon.sender, -float("inf")) > self.window_s:
            self._prune(beacon.sender, seen, now_s)  # forget what the window refuses anyway
        return None

    def _prune(self, sender: str, seqs: dict[int, float], now_s: float) -> None:
        limit = now_s - self.window_s - 1e-9 - 1e-6
        for seq in [q for q, g in seqs.items() if g < limit]:
            del seqs[seq]
        self._pruned_at[sender] = now_s


def decode_sig(text) -> bytes | None:
    """The signature bytes of a beacon's ``sig`` (base64), or None if it is not that."""
    if not isinstance(text, str) or len(text) > 200:
        return None
    try:
        return base64.b64decode(text, validate=True)
    except ValueError:
        return None


def encode_sig(sig: bytes) -> str:
    return _b64(sig)


__all__ = ["ENV_VAR", "REASONS", "RunPki", "Signer", "SigningError", "Verifier", "decode_sig", "encode_sig",
           "from_environment", "load_certs", "read_signing", "run_pki", "signing_document", "signing_file",
           "write_signing_files"]

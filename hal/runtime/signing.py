"""End-to-end signatures of the messages that move the arm, under ``--tls``.

Zenoh's access control (:mod:`hal.runtime.access`) judges a message by the certificate of the
link it came on: a message a router relays comes on the router's link, and the rules cannot
look into a payload, so they cannot tell which controller published a command, nor stop a
process holding one controller certificate from writing another controller's id into it.
So, under ``--tls``, every program that acts as a controller (``vservo controller``,
``vservo doctor --cell``, ``vservo calibrate hand-eye --live``) signs each message on the
keys of :func:`signed_keys` (joint velocity commands, arm requests, takeover requests) with its
certificate's private key (ECDSA P-256, SHA-256), and the HAL checks them in the subscriber's
callback, before the message reaches its inbox (off the control loop):

- the **attachment** of the Zenoh put (:func:`pack_attachment`) carries the signature and the
  signer's certificate (DER); the signature covers :data:`DOMAIN`, the key expression and the
  payload, so a signed arm request is no takeover request and no other key's message;
- the certificate must be signed by the HAL's CA (``ca.pem``), valid now, and a controller's
  (common name ``controller``); verified certificates are cached (by their bytes, at most
  :data:`MAX_CERTIFICATES`);
- **the certificate names the id**: a controller's id is ``<name>.<Zenoh session id>``, its
  *name* being its certificate's (:func:`controller_name`: ``controller``, or
  ``controller-NAME`` for one issued with ``vservo certs --controller NAME``), and a message
  whose ``controller_id`` does not start with the signer's name and a dot is refused: a
  certificate can speak only for the ids it names, armed or not;
- **replay**: per key and id, each ``seq`` must be greater than the last one accepted (a
  table of the :data:`MAX_IDS` ids heard from most recently);
- **a budget per certificate**, spent before anything costly: checking a signature takes
  60–100 µs of the subscriber's thread, so each certificate (by its bytes, in the attachment)
  may have at most :data:`SIGNER_BUDGET` messages checked (the inbox's budget of one sender),
  and the messages over it are dropped before their signature is read; a flood of
  well-formed messages with bad signatures under a valid certificate costs a table look-up
  each beyond that, and never spends another certificate's budget; certificates not seen
  before are checked against the CA at most :data:`NEW_CERTIFICATE_BUDGET` together (a
  certificate already verified, the armed controller's, never waits for them).

What is refused is counted in the program's :class:`hal.runtime.inbox.DropCounters`:
``unsigned`` (no attachment), ``signature`` (a malformed attachment, a certificate the CA did
not sign or out of its validity, a bad signature), ``signer`` (a certificate that is not a
controller's, or an id it does not name), ``replay``, ``rate_signer`` (a certificate over
its budget). Without ``--tls`` nothing is signed nor checked.

A process holding a controller's own private key is that controller: nothing here can tell
them apart (a key compromise); give each controller its own certificate
(``vservo certs --controller NAME``) so that two controllers never share a key.
"""

from __future__ import annotations

import collections
import datetime
import hashlib
import struct
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import TypeVar

from hal.runtime.access import CONTROLLER, MissingCertificate, certificate_paths
from hal.runtime.codec import DecodeError, Message, decode
from hal.runtime.errors import RuntimeFault
from hal.runtime.inbox import SENDER_BUDGET, Budget, DropCounters, TokenBucket
from hal.runtime.keys import Keys

M = TypeVar("M", bound=Message)

#: what every signature covers first (then the key expression, a NUL byte, the payload)
DOMAIN = b"vservo signed message v1\0"
#: the attachment's first byte: its format
ATTACHMENT_VERSION = 1
#: the largest attachment read [bytes] (a certificate is about 500 bytes, a signature 72)
MAX_ATTACHMENT = 4096
#: certificates kept, verified and refused
MAX_CERTIFICATES = 64
#: ids whose last seq is kept, per key (the least recently heard from is forgotten first)
MAX_IDS = 1024
#: the budget of one certificate's messages whose signature is checked [messages/s, messages]:
#: the inbox's budget of one sender (the signature is checked before the inbox sees them)
SIGNER_BUDGET = SENDER_BUDGET
#: the budget of the certificates not seen before, together [certificates/s, certificates]:
#: checking one against the CA costs about a millisecond
NEW_CERTIFICATE_BUDGET = Budget(rate=20.0, burst=20.0)
#: the separator between a controller's name and its session id in its id
ID_SEPARATOR = "."
_HEADER = struct.Struct("<BH")  # version, signature length [bytes]


class SigningError(RuntimeFault):
    """The certificate ``path`` cannot sign commands: ``reason`` says why."""

    def __init__(self, path: Path, reason: str) -> None:
        self.path = path
        self.reason = reason
        super().__init__(f"cannot sign commands with {path}: {reason}")


def signed_keys(keys: Keys) -> frozenset[str]:
    """The keys whose messages are signed under ``--tls``: the ones that move the arm."""
    return frozenset((keys.command, keys.arm_request, keys.takeover_request))


def signed_bytes(key: str, payload: bytes) -> bytes:
    """What the signature of ``payload`` put on ``key`` covers."""
    return DOMAIN + key.encode() + b"\0" + payload


def pack_attachment(signature: bytes, certificate_der: bytes) -> bytes:
    """The attachment of a signed put: version, signature length, signature, certificate (DER)."""
    return _HEADER.pack(ATTACHMENT_VERSION, len(signature)) + signature + certificate_der


def unpack_attachment(attachment: bytes) -> tuple[bytes, bytes]:
    """(signature, certificate DER) of ``attachment`` (ValueError when malformed)."""
    if len(attachment) > MAX_ATTACHMENT:
        raise ValueError(f"attachment of {len(attachment)} bytes, at most {MAX_ATTACHMENT}")
    if len(attachment) < _HEADER.size:
        raise ValueError(f"attachment of {len(attachment)} bytes, too short")
    version, n = _HEADER.unpack_from(attachment)
    if version != ATTACHMENT_VERSION:
        raise ValueError(f"attachment version {version}, this code reads {ATTACHMENT_VERSION}")
    signature, der = attachment[_HEADER.size : _HEADER.size + n], attachment[_HEADER.size + n :]
    if len(signature) != n or not der:
        raise ValueError("attachment truncated")
    return signature, der


def common_name(cert) -> str:
    """The certificate's subject common name ("" when it has none)."""
    from cryptography.x509.oid import NameOID

    names = cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)
    return str(names[0].value) if names else ""


def controller_name(cert) -> str:
    """The name a controller certificate gives its holder: the subject's ``pseudonym``
    (``controller-NAME``, written by ``vservo certs --controller NAME``), else its common name."""
    from cryptography.x509.oid import NameOID

    names = cert.subject.get_attributes_for_oid(NameOID.PSEUDONYM)
    return str(names[0].value) if names else common_name(cert)


def names_id(name: str, controller_id: str) -> bool:
    """Whether ``controller_id`` is one of the ids that the certificate named ``name`` speaks for."""
    head, sep, tail = controller_id.partition(ID_SEPARATOR)
    return bool(sep) and bool(tail) and head == name


class MessageSigner:
    """Signs the messages a controller puts on :func:`signed_keys` (see the module docstring)."""

    def __init__(self, private_key, certificate) -> None:
        from cryptography.hazmat.primitives import hashes, serialization
        from cryptography.hazmat.primitives.asymmetric import ec

        self._key = private_key
        self._algorithm = ec.ECDSA(hashes.SHA256())
        self.certificate_der = certificate.public_bytes(serialization.Encoding.DER)
        #: the certificate's name, the first part of this controller's id
        self.name = controller_name(certificate)

    @classmethod
    def load(cls, tls_dir: Path, identity: str) -> MessageSigner:
        """The signer of certificate ``identity`` of ``tls_dir`` (:class:`SigningError` when it
        is not a controller's: the HAL would refuse what it signs)."""
        from cryptography import x509
        from cryptography.hazmat.primitives import serialization
        from cryptography.hazmat.primitives.asymmetric import ec

        paths = certificate_paths(Path(tls_dir), identity)
        try:
            cert = x509.load_pem_x509_certificate(paths["certificate"].read_bytes())
            key = serialization.load_pem_private_key(paths["key"].read_bytes(), password=None)
        except (OSError, ValueError, TypeError) as exc:
            raise SigningError(paths["certificate"], str(exc)) from None
        if common_name(cert) != CONTROLLER:
            raise SigningError(paths["certificate"], f"its common name is {common_name(cert)!r}, not {CONTROLLER!r}: the HAL refuses commands it signs")
        if not isinstance(key, ec.EllipticCurvePrivateKey):
            raise SigningError(paths["key"], "not an ECDSA key (make the certificates with vservo certs)")
        return cls(key, cert)

    def instance_id(self, session_id: str) -> str:
        """This controller's id for Zenoh session ``session_id``: ``<name>.<session id>``."""
        return f"{self.name}{ID_SEPARATOR}{session_id}"

    def attachment(self, key: str, payload: bytes) -> bytes:
        """The attachment that signs ``payload`` put on ``key``."""
        return pack_attachment(self._key.sign(signed_bytes(key, payload), self._algorithm), self.certificate_der)


def signer_from_args(args, program: str) -> MessageSigner | None:
    """The signer of a program that acts as a controller: None without ``--tls``, else that of
    its certificate (``--identity``, default ``program``)."""
    tls_dir = getattr(args, "tls", None)
    if tls_dir is None:
        return None
    return MessageSigner.load(Path(tls_dir), getattr(args, "identity", None) or program)


class Rejected(Exception):
    """A signed message refused for ``reason`` (a drop counter's name): ``text`` says why."""

    def __init__(self, reason: str, text: str) -> None:
        self.reason = reason
        self.text = text
        super().__init__(text)


def _remember(lock: threading.Lock, cache: collections.OrderedDict, key: bytes, value: object) -> None:
    """Put ``value`` in ``cache`` under ``key``, forgetting the oldest beyond :data:`MAX_CERTIFICATES`."""
    with lock:
        cache[key] = value
        while len(cache) > MAX_CERTIFICATES:
            cache.popitem(last=False)


class SignatureVerifier:
    """Checks the signed messages a HAL receives (see the module docstring).

    :param ca_certificate: the CA every signer's certificate must be signed by.
    :param drops: where refusals are counted.
    :param clock: the wall clock [s since the epoch] for the certificates' validity.
    :param budget: each certificate's budget of checked messages (see the module docstring).
    :param monotonic: the clock of the budgets [s].
    """

    def __init__(
        self, ca_certificate, drops: DropCounters, *, clock: Callable[[], float] | None = None,
        budget: Budget = SIGNER_BUDGET, monotonic: Callable[[], float] = time.monotonic,
    ) -> None:  # fmt: skip
        from cryptography.hazmat.primitives import hashes
        from cryptography.hazmat.primitives.asymmetric import ec

        self.ca = ca_certificate
        self.drops = drops
        self._clock = clock
        self._algorithm = ec.ECDSA(hashes.SHA256())
        self._lock = threading.Lock()
        #: certificate DER -> (certificate, its public key, its controller name), each checked once
        self._certificates: collections.OrderedDict[bytes, tuple[object, object, str]] = collections.OrderedDict()
        self._refused: collections.OrderedDict[bytes, tuple[str, str]] = collections.OrderedDict()  # DER -> (reason, text)
        self._last_seq: dict[str, collections.OrderedDict[str, int]] = collections.defaultdict(collections.OrderedDict)
        self.budget = budget
        self._monotonic = monotonic
        #: certificate DER -> its budget (the :data:`MAX_CERTIFICATES` heard from most recently)
        self._buckets: collections.OrderedDict[bytes, TokenBucket] = collections.OrderedDict()
        self._new_certificates = TokenBucket(NEW_CERTIFICATE_BUDGET, monotonic())
        self.accepted = 0

    @classmethod
    def from_dir(cls, tls_dir: Path, drops: DropCounters) -> SignatureVerifier:
        """The verifier that trusts the CA ``ca.pem`` of ``tls_dir``."""
        from cryptography import x509

        path = Path(tls_dir) / "ca.pem"
        if not path.is_file():
            raise MissingCertificate(path, "ca")
        return cls(x509.load_pem_x509_certificate(path.read_bytes()), drops)

    def hook(self, message_type: type[M], sender: Callable[[M], str]) -> Callable[[str, bytes, bytes | None], bool]:
        """``check(key, payload, attachment)`` for messages of ``message_type``, whose id is
        ``sender(msg)`` (what :meth:`hal.runtime.node.NodeRuntime.sender_inbox` calls before
        its inbox sees a payload)."""
        return lambda key, payload, attachment: self.check(key, payload, attachment, message_type, sender)

    def check(self, key: str, payload: bytes, attachment: bytes | None, message_type: type[M], sender: Callable[[M], str]) -> bool:
        """Whether ``payload`` put on ``key`` with ``attachment`` is a message the certificate
        of a controller signed for its own id, newer than the last; a refusal is counted. A
        payload that does not decode passes, for the inbox to count it as such."""
        try:
            self._check(key, payload, attachment, message_type, sender)
        except Rejected as exc:
            self.drops.count(exc.reason, f"{key}: {exc.text}")
            return False
        return True

    def _check(self, key: str, payload: bytes, attachment: bytes | None, message_type: type[M], sender: Callable[[M], str]) -> None:
        from cryptography.exceptions import InvalidSignature

        if attachment is None:
            raise Rejected("unsigned", "message without a signature refused (under TLS the commands are signed)")
        try:
            signature, der = unpack_attachment(attachment)
        except ValueError as exc:
            raise Rejected("signature", f"bad signature attachment: {exc}") from None
        if not self._spend(der):
            raise Rejected("rate_signer", f"a certificate over its budget of {self.budget.rate:g} messages/s: dropped before its signature is checked")
        public_key, name = self._certificate(der)
        try:
            public_key.verify(signature, signed_bytes(key, payload), self._algorithm)
        except InvalidSignature:
            raise Rejected("signature", f"bad signature from certificate {name}") from None
        try:
            msg = decode(payload, message_type)
        except DecodeError:
            return  # the inbox counts it
        cid = sender(msg)
        if not names_id(name, cid):
            raise Rejected("signer", f"controller id {cid[:80]!r} is not named by certificate {name} (its ids are {name}{ID_SEPARATOR}<session>)")
        with self._lock:
            seen = self._last_seq[key]
            last = seen.get(cid)
            if last is not None and msg.seq <= last:
                raise Rejected("replay", f"seq {msg.seq} of controller {cid} after {last}: a replay refused")
            seen[cid] = msg.seq
            seen.move_to_end(cid)
            while len(seen) > MAX_IDS:
                seen.popitem(last=False)
            self.accepted += 1

    def _spend(self, der: bytes) -> bool:
        """Spend one message of certificate ``der``'s budget; whether it had one."""
        now = self._monotonic()
        with self._lock:
            bucket = self._buckets.get(der)
            if bucket is None:
                bucket = self._buckets[der] = TokenBucket(self.budget, now)
                while len(self._buckets) > MAX_CERTIFICATES:
                    self._buckets.popitem(last=False)
            else:
                self._buckets.move_to_end(der)
            return bucket.take(now)

    def _certificate(self, der: bytes) -> tuple[object, str]:
        """(public key, controller name) of the certificate ``der``, checked and cached (a
        refused one too: the same bad certificate again costs a look-up, not a check)."""
        with self._lock:
            hit = self._certificates.get(der)
            if hit is not None:
                self._certificates.move_to_end(der)
            refused = self._refused.get(der)
        if refused is not None:
            raise Rejected(*refused)
        if hit is None:
            with self._lock:
                spent = not self._new_certificates.take(self._monotonic())
            if spent:
                raise Rejected("rate_signer", f"the certificates not seen before over their budget of {NEW_CERTIFICATE_BUDGET.rate:g}/s: dropped before it is checked")
            try:
                hit = self._verify_certificate(der)
            except Rejected as exc:
                _remember(self._lock, self._refused, der, (exc.reason, exc.text))
                raise
            _remember(self._lock, self._certificates, der, hit)
        cert, public_key, name = hit
        if not self._valid_now(cert):
            raise Rejected("signature", f"certificate {name} is outside its validity")
        return public_key, name

    def _verify_certificate(self, der: bytes) -> tuple[object, object, str]:
        from cryptography import x509
        from cryptography.exceptions import InvalidSignature
        from cryptography.hazmat.primitives.asymmetric import ec

        fingerprint = hashlib.sha256(der).hexdigest()[:16]
        try:
            cert = x509.load_der_x509_certificate(der)
        except ValueError:
            raise Rejected("signature", f"unreadable certificate (sha256 {fingerprint}...)") from None
        try:
            cert.verify_directly_issued_by(self.ca)
        except (ValueError, TypeError, InvalidSignature):
            raise Rejected("signature", f"certificate {common_name(cert)!r} (sha256 {fingerprint}...) is not signed by the CA") from None
        if common_name(cert) != CONTROLLER:
            raise Rejected("signer", f"certificate {common_name(cert)!r} is not a controller's")
        if not isinstance(cert.public_key(), ec.EllipticCurvePublicKey):
            raise Rejected("signature", f"certificate {controller_name(cert)} has no ECDSA key")
        return cert, cert.public_key(), controller_name(cert)

    def _valid_now(self, cert) -> bool:
        now = datetime.datetime.now(datetime.timezone.utc) if self._clock is None else datetime.datetime.fromtimestamp(self._clock(), datetime.timezone.utc)
        return cert.not_valid_before_utc <= now <= cert.not_valid_after_utc

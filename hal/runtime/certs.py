"""``vservo certs``: a certificate authority and one certificate per program identity.

Writes into ``--output`` (default ``./vservo-certs``): ``ca.pem`` / ``ca.key`` (the CA; keep
``ca.key`` off the robots), and ``<identity>.pem`` / ``<identity>.key`` for each identity of
:data:`DEFAULT_IDENTITIES` (or those given with ``--identity``), plus ``controller-NAME`` for
each ``--controller NAME`` (one key per controller instance, so that two controllers never
share one) and ``router`` with ``--router`` only (a router's certificate is issued when asked
for). Each certificate has its identity as common name (what the access-control rules
match), but the controllers': theirs is ``controller`` and their name, ``controller`` or
``controller-NAME``, is the subject's pseudonym (what names their ids, see
:mod:`hal.runtime.signing`). The host names / addresses of ``--hostname`` are the subject
alternative names (what a TLS client verifies when it connects to ``tls/<host>:<port>``;
default ``localhost`` and ``127.0.0.1``). With the ``router`` identity it also writes
``zenohd-router.json5``, a zenohd configuration with the same TLS and access-control rules.

Keys are ECDSA P-256, made with the ``cryptography`` package (pyca, the library behind
most Python TLS tooling), in-process: no ``openssl`` command is needed, and the files are
PEM (certificates) and unencrypted PKCS#8 (keys, mode 0600), as Zenoh's TLS reads them.
"""

from __future__ import annotations

import argparse
import datetime
import ipaddress
import re
import sys
from collections.abc import Sequence
from pathlib import Path

from hal.runtime.access import CONTROLLER, PUBLISHERS, ROUTER, is_controller_identity
from hal.runtime.errors import RuntimeFault

DEFAULT_HOSTS = ("localhost", "127.0.0.1")
#: the identities issued unless told otherwise: every program's, the router's only on request
DEFAULT_IDENTITIES: tuple[str, ...] = tuple(PUBLISHERS)
#: the longest controller instance name (``--controller NAME``) [characters]: its ids
#: (``controller-NAME.<session id>``) stay within 64 bytes
MAX_CONTROLLER_NAME = 16
_NAME = re.compile(r"^[A-Za-z0-9_\-]+$")
#: validity of the certificates [days] (825: the longest that Apple's TLS stack accepts)
DEFAULT_DAYS = 825


class CertificateError(RuntimeFault):
    """Certificates could not be made while ``step``: ``reason`` says why."""

    def __init__(self, step: str, reason: str) -> None:
        self.step = step
        self.reason = reason
        super().__init__(f"cannot make certificates while {step}: {reason.strip()}")


def _san(hosts: Sequence[str]):
    from cryptography import x509

    names = []
    for host in hosts:
        try:
            names.append(x509.IPAddress(ipaddress.ip_address(host)))
        except ValueError:
            names.append(x509.DNSName(host))
    return x509.SubjectAlternativeName(names)


def _out_dir(out: Path) -> Path:
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise CertificateError(f"writing into {out}", f"{out} exists and is not a directory; choose another --output")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise CertificateError(f"creating {out}", str(exc)) from None
    return out


def _write_key(path: Path, key) -> None:
    from cryptography.hazmat.primitives import serialization

    pem = key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption())
    path.write_bytes(pem)
    path.chmod(0o600)


def _write_cert(path: Path, cert) -> None:
    from cryptography.hazmat.primitives import serialization

    path.write_bytes(cert.public_bytes(serialization.Encoding.PEM))


def _subject(identity: str):
    """The subject of ``identity``'s certificate: its common name, but a controller's
    (``controller``, its name as the pseudonym)."""
    from cryptography import x509
    from cryptography.x509.oid import NameOID

    if is_controller_identity(identity):
        return x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, CONTROLLER), x509.NameAttribute(NameOID.PSEUDONYM, identity)])
    return x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, identity)])


def _builder(subject: str, issuer_cn: str, public_key, days: int, *, ca: bool):
    """A certificate of ``subject`` issued by ``issuer_cn``, valid from 5 minutes ago for
    ``days``, with its basic constraints and key usage (critical both): a CA's signs
    certificates and CRLs, an identity's signs its TLS handshakes."""
    from cryptography import x509
    from cryptography.x509.oid import NameOID

    now = datetime.datetime.now(datetime.timezone.utc)
    usage = x509.KeyUsage(
        digital_signature=not ca, content_commitment=False, key_encipherment=False, data_encipherment=False,
        key_agreement=False, key_cert_sign=ca, crl_sign=ca, encipher_only=False, decipher_only=False,
    )  # fmt: skip
    return (
        x509.CertificateBuilder()
        .subject_name(_subject(subject))
        .issuer_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, issuer_cn)]))
        .public_key(public_key)
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(minutes=5))
        .not_valid_after(now + datetime.timedelta(days=days))
        .add_extension(x509.BasicConstraints(ca=ca, path_length=None), critical=True)
        .add_extension(usage, critical=True)
    )


def make_ca(out: Path, days: int = DEFAULT_DAYS) -> None:
    """Write ``out/ca.pem`` and ``out/ca.key`` (a self-signed CA, CN ``vservo-ca``)."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes
    from cryptography.hazmat.primitives.asymmetric import ec

    out = _out_dir(out)
    key = ec.generate_private_key(ec.SECP256R1())
    cert = (
        _builder("vservo-ca", "vservo-ca", key.public_key(), days, ca=True)
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
        .sign(key, hashes.SHA256())
    )
    _write_key(out / "ca.key", key)
    _write_cert(out / "ca.pem", cert)


def _load_ca(out: Path, identity: str):
    from cryptography import x509
    from cryptography.hazmat.primitives import serialization

    if not (out / "ca.pem").is_file() or not (out / "ca.key").is_file():
        raise CertificateError(f"signing {identity!r}", f"no CA in {out}: run `vservo certs --out {out}` first")
    try:
        ca_cert = x509.load_pem_x509_certificate((out / "ca.pem").read_bytes())
        ca_key = serialization.load_pem_private_key((out / "ca.key").read_bytes(), password=None)
    except (ValueError, TypeError) as exc:
        raise CertificateError(f"reading the CA in {out}", f"{exc} (make a new one with --new-ca)") from None
    return ca_cert, ca_key


def make_identity(out: Path, identity: str, hosts: Sequence[str] = DEFAULT_HOSTS, days: int = DEFAULT_DAYS) -> None:
    """Write ``out/<identity>.pem`` / ``.key``, signed by the CA in ``out``, CN = ``identity``
    (a controller's: ``controller``, pseudonym ``identity``), valid for ``hosts`` (subject
    alternative names), for both TLS server and client use."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    out = _out_dir(out)
    ca_cert, ca_key = _load_ca(out, identity)
    if not hosts:
        raise CertificateError(f"signing {identity!r}", "at least one --host is needed")
    key = ec.generate_private_key(ec.SECP256R1())
    issuer = ca_cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value
    cert = (
        _builder(identity, str(issuer), key.public_key(), days, ca=False)
        .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]), critical=False)
        .add_extension(_san(hosts), critical=False)
        .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()), critical=False)
        .sign(ca_key, hashes.SHA256())
    )
    _write_key(out / f"{identity}.key", key)
    _write_cert(out / f"{identity}.pem", cert)


def controller_identity(name: str) -> str:
    """The identity (file name, pseudonym) of controller instance ``name``: ``controller-NAME``."""
    return f"{CONTROLLER}-{name}"


def identity_problem(identity: str) -> str:
    """Why ``identity`` cannot be issued ("" when it can): letters, digits, '_' and '-'; a
    controller instance's name (after ``controller-``) has 1 to :data:`MAX_CONTROLLER_NAME` of them."""
    if not _NAME.match(identity):
        return f"{identity!r} is not a valid identity: use letters, digits, '_' and '-'"
    name = identity[len(controller_identity("")) :]
    if is_controller_identity(identity) and identity != CONTROLLER and not 0 < len(name) <= MAX_CONTROLLER_NAME:
        return f"{identity!r}: a controller's name has 1 to {MAX_CONTROLLER_NAME} characters after controller-"
    return ""


def generate(out: Path, identities: Sequence[str] = DEFAULT_IDENTITIES, hosts: Sequence[str] = DEFAULT_HOSTS, *, new_ca: bool = False) -> list[Path]:
    """Create the CA (unless one exists and not ``new_ca``) and each identity's certificate;
    return the files written."""
    out = _out_dir(out)
    if new_ca or not (out / "ca.pem").is_file():
        make_ca(out)
    written = [out / "ca.pem", out / "ca.key"]
    for identity in identities:
        make_identity(out, identity, hosts)
        written += [out / f"{identity}.pem", out / f"{identity}.key"]
    return written


def write_router_config(out: Path, robot: str = "arm", listen: str = "tls/0.0.0.0:7447") -> Path:
    """``out/zenohd-router.json5``: a zenohd configuration with mutual TLS as identity
    ``router`` and the access-control rules of robot ``robot`` (see :mod:`hal.runtime.access`)."""
    import json

    from hal.runtime.access import tls_settings

    settings = tls_settings(out, ROUTER, keys_robot=robot, relay=True)
    conf = {
        "mode": "router",
        "listen": {"endpoints": [listen]},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {"link": {"tls": settings["transport/link/tls"]}},
        "access_control": settings["access_control"],
    }
    path = out / "zenohd-router.json5"
    path.write_text("// zenohd --config " + path.name + "   (made by vservo certs)\n" + json.dumps(conf, indent=2) + "\n")
    return path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from hal.runtime import cli_args
    from hal.runtime.config import robot_name

    cli_args.one_line_errors(parser)
    output = parser.add_argument("--output", "-o", type=Path, default=Path("vservo-certs"), metavar="DIR",
                                 help="folder to write (default ./vservo-certs; made if missing, its parent must exist)")  # fmt: skip
    cli_args.add_deprecated_alias(parser, "--out", output)
    parser.add_argument("--identity", action="append", default=None, help=f"identity to issue (repeatable; default: {', '.join(DEFAULT_IDENTITIES)}); controller-NAME is a controller's")
    parser.add_argument("--controller", action="append", default=[], metavar="NAME",
                        help=f"also issue controller-NAME, a controller instance's own certificate (repeatable; at most {MAX_CONTROLLER_NAME} characters)")  # fmt: skip
    parser.add_argument("--router", action="store_true", help="also issue the router's certificate and zenohd-router.json5 (for vservo router or zenohd; not issued otherwise)")
    hostname = parser.add_argument("--hostname", action="append", type=cli_args.host_name, default=None, metavar="HOST",
                                   help="host name or IP address the certificates are valid for (repeatable; default localhost, 127.0.0.1)")  # fmt: skip
    cli_args.add_deprecated_alias(parser, "--host", hostname)
    parser.add_argument("--new-ca", action="store_true", help="replace an existing CA (invalidates every certificate it signed)")
    parser.add_argument("--robot", type=robot_name, default="arm", help="robot name for the access-control rules of zenohd-router.json5 (default arm)")


def run(args: argparse.Namespace) -> int:
    from hal.runtime.cli_args import guarded

    return guarded("certs", lambda: _run(args))


def _run(args: argparse.Namespace) -> int:
    from hal.runtime.cli_args import UsageError, output_folder

    controllers = [controller_identity(name) for name in args.controller]
    for option, identity in [("--identity", i) for i in args.identity or ()] + [("--controller", i) for i in controllers]:
        problem = identity_problem(identity)
        if problem:
            raise UsageError(option, problem)
    output_folder(args.output, "--output")
    try:
        identities = list(args.identity or DEFAULT_IDENTITIES)
        identities += [i for i in [*controllers, *([ROUTER] if args.router else [])] if i not in identities]
        files = generate(args.output, identities, args.hostname or DEFAULT_HOSTS, new_ca=args.new_ca)
        if ROUTER in identities:
            files.append(write_router_config(args.output, args.robot))
    except (CertificateError, OSError) as exc:
        print(f"vservo certs: {exc}", file=sys.stderr)
        return 1
    for f in files:
        print(f)
    print(f"run each program with --tls {args.output} (and --identity NAME when it is not the program's name)")
    return 0

"""``vservo certs``: a certificate authority and one certificate per program identity.

Writes into ``--out`` (default ``./vservo-certs``): ``ca.pem`` / ``ca.key`` (the CA; keep
``ca.key`` off the robots), and ``<identity>.pem`` / ``<identity>.key`` for each identity of
:data:`hal.runtime.access.IDENTITIES` (or those given with ``--identity``). Each certificate has
its identity as common name (what the access-control rules match) and the host names /
addresses of ``--host`` as subject alternative names (what a TLS client verifies when it
connects to ``tls/<host>:<port>``; default ``localhost`` and ``127.0.0.1``). With the
``router`` identity it also writes ``zenohd-router.json5``, a zenohd configuration with
the same TLS and access-control rules.

Keys are ECDSA P-256. The work is done by the ``openssl`` command-line tool rather than
the ``cryptography`` Python package: openssl is present wherever Debian's
``ca-certificates`` is (so on every machine that runs pip), and it adds no dependency.
"""

from __future__ import annotations

import argparse
import ipaddress
import shutil
import subprocess
import sys
import tempfile
from collections.abc import Sequence
from pathlib import Path

from hal.runtime.access import IDENTITIES
from hal.runtime.errors import RuntimeFault

DEFAULT_HOSTS = ("localhost", "127.0.0.1")


class CertificateError(RuntimeFault):
    """openssl failed while ``step``: ``stderr`` is its message."""

    def __init__(self, step: str, stderr: str) -> None:
        self.step = step
        self.stderr = stderr
        super().__init__(f"openssl failed while {step}: {stderr.strip()}")


def _openssl(step: str, *args: str) -> None:
    exe = shutil.which("openssl")
    if exe is None:
        raise CertificateError(step, "the openssl command is not installed (apt-get install openssl)")
    proc = subprocess.run([exe, *args], capture_output=True, text=True)
    if proc.returncode != 0:
        raise CertificateError(step, proc.stderr)


def _san(hosts: Sequence[str]) -> str:
    entries = []
    for host in hosts:
        try:
            ipaddress.ip_address(host)
            entries.append(f"IP:{host}")
        except ValueError:
            entries.append(f"DNS:{host}")
    return ",".join(entries)


def make_ca(out: Path, days: int = 825) -> None:
    """Write ``out/ca.pem`` and ``out/ca.key`` (a self-signed CA)."""
    out.mkdir(parents=True, exist_ok=True)
    _openssl(
        "creating the CA",
        "req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes",
        "-keyout", str(out / "ca.key"), "-out", str(out / "ca.pem"), "-days", str(days),
        "-subj", "/CN=vservo-ca",
        "-addext", "basicConstraints=critical,CA:TRUE",
        "-addext", "keyUsage=critical,keyCertSign,cRLSign",
    )  # fmt: skip
    (out / "ca.key").chmod(0o600)


def make_identity(out: Path, identity: str, hosts: Sequence[str] = DEFAULT_HOSTS, days: int = 825) -> None:
    """Write ``out/<identity>.pem`` / ``.key``, signed by the CA in ``out``, CN = ``identity``."""
    if not (out / "ca.pem").is_file() or not (out / "ca.key").is_file():
        raise CertificateError(f"signing {identity!r}", f"no CA in {out}: run `vservo certs --out {out}` first")
    with tempfile.TemporaryDirectory() as tmp:
        csr = Path(tmp) / "req.csr"
        ext = Path(tmp) / "ext.cnf"
        ext.write_text(
            "basicConstraints=CA:FALSE\n"
            "keyUsage=critical,digitalSignature\n"
            "extendedKeyUsage=serverAuth,clientAuth\n"
            f"subjectAltName={_san(hosts)}\n"
        )
        _openssl(
            f"creating the key of {identity!r}",
            "req", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes",
            "-keyout", str(out / f"{identity}.key"), "-out", str(csr), "-subj", f"/CN={identity}",
        )  # fmt: skip
        _openssl(
            f"signing the certificate of {identity!r}",
            "x509", "-req", "-in", str(csr), "-CA", str(out / "ca.pem"), "-CAkey", str(out / "ca.key"),
            "-CAcreateserial", "-out", str(out / f"{identity}.pem"), "-days", str(days), "-extfile", str(ext),
        )  # fmt: skip
    (out / f"{identity}.key").chmod(0o600)


def generate(out: Path, identities: Sequence[str] = IDENTITIES, hosts: Sequence[str] = DEFAULT_HOSTS, *, new_ca: bool = False) -> list[Path]:
    """Create the CA (unless one exists and not ``new_ca``) and each identity's certificate;
    return the files written."""
    out = Path(out)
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

    settings = tls_settings(out, "router", keys_robot=robot)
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
    parser.add_argument("--out", "-o", type=Path, default=Path("vservo-certs"), help="directory to write (default ./vservo-certs)")
    parser.add_argument("--identity", action="append", default=None, help=f"identity to issue (repeatable; default all: {', '.join(IDENTITIES)})")
    parser.add_argument("--host", action="append", default=None, help="host name or IP the certificates are valid for (repeatable; default localhost, 127.0.0.1)")
    parser.add_argument("--new-ca", action="store_true", help="replace an existing CA (invalidates every certificate it signed)")
    parser.add_argument("--robot", default="arm", help="robot name for the access-control rules of zenohd-router.json5 (default arm)")


def run(args: argparse.Namespace) -> int:
    try:
        identities = args.identity or IDENTITIES
        files = generate(args.out, identities, args.host or DEFAULT_HOSTS, new_ca=args.new_ca)
        if "router" in identities:
            files.append(write_router_config(args.out, args.robot))
    except CertificateError as exc:
        print(f"vservo certs: {exc}", file=sys.stderr)
        return 1
    for f in files:
        print(f)
    print(f"run each program with --tls {args.out} (and --identity NAME when it is not the program's name)")
    return 0

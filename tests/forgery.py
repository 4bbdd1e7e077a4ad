"""What the tests of issue 26 forge with: a signer of any certificate's key."""

from __future__ import annotations

from pathlib import Path


def key_signer(certs: Path, identity: str):
    """A :class:`hal.runtime.signing.MessageSigner` of certificate ``identity``'s key, a
    controller's or not (an intruder's: ``MessageSigner.load`` refuses one that is not a
    controller's)."""
    from cryptography import x509
    from cryptography.hazmat.primitives import serialization

    from hal.runtime.signing import MessageSigner

    key = serialization.load_pem_private_key((certs / f"{identity}.key").read_bytes(), password=None)
    return MessageSigner(key, x509.load_pem_x509_certificate((certs / f"{identity}.pem").read_bytes()))

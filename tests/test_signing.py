"""End-to-end signatures of the commands and arm requests under TLS (hal.runtime.signing), and
the certificates `vservo certs` issues for them: in one process, no Zenoh session."""

from __future__ import annotations

import statistics
import time

import numpy as np
import pytest

from hal.messages import ArmRequest, JointVelocityCommand
from hal.runtime.inbox import DropCounters
from hal.runtime.keys import Keys

KEYS = Keys("sig")
SENDER = lambda m: m.controller_id  # noqa: E731


@pytest.fixture(scope="module")
def certs(tmp_path_factory):
    from hal.runtime.certs import generate

    d = tmp_path_factory.mktemp("certs")
    generate(d, ["controller", "controller-a", "controller-b", "vision", "router"])
    return d


@pytest.fixture(scope="module")
def other_ca(tmp_path_factory):
    """A second CA, with a controller certificate of its own (same names, other keys)."""
    from hal.runtime.certs import generate

    d = tmp_path_factory.mktemp("other-ca")
    generate(d, ["controller-a"])
    return d


def _verifier(certs):
    from hal.runtime.signing import SignatureVerifier

    drops = DropCounters()
    return SignatureVerifier.from_dir(certs, drops), drops


def _signer(certs, identity):
    from hal.runtime.signing import MessageSigner

    return MessageSigner.load(certs, identity)


def _command(seq, cid, v=0.1):
    return JointVelocityCommand(seq, 0.0, cid, np.full(6, v)).encode()


def _check(verifier, key, payload, attachment, message_type=JointVelocityCommand):
    return verifier.check(key, payload, attachment, message_type, SENDER)


def test_a_controller_s_signed_commands_pass_and_each_refusal_is_counted_by_reason(certs, other_ca):
    verifier, drops = _verifier(certs)
    a = _signer(certs, "controller-a")
    cid = a.instance_id("0123abcd")
    assert a.name == "controller-a" and cid == "controller-a.0123abcd"
    good = _command(1, cid)
    assert _check(verifier, KEYS.command, good, a.attachment(KEYS.command, good))
    # no signature at all
    assert not _check(verifier, KEYS.command, _command(2, cid), None)
    # the payload changed after signing (a forged velocity under the owner's signature)
    signed = _command(3, cid)
    assert not _check(verifier, KEYS.command, _command(3, cid, v=0.5), a.attachment(KEYS.command, signed))
    # a signature of another key: an arm request signed for arm_request is no takeover request
    req = ArmRequest(4, 0.0, cid).encode()
    assert not _check(verifier, KEYS.takeover_request, req, a.attachment(KEYS.arm_request, req), ArmRequest)
    # garbage and oversized attachments
    assert not _check(verifier, KEYS.command, _command(5, cid), b"\x01\xff")
    assert not _check(verifier, KEYS.command, _command(6, cid), b"\x01" * 10_000)
    # a certificate of another CA, with the same name
    stranger = _signer(other_ca, "controller-a")
    p = _command(7, cid)
    assert not _check(verifier, KEYS.command, p, stranger.attachment(KEYS.command, p))
    assert not _check(verifier, KEYS.command, p, stranger.attachment(KEYS.command, p))  # refused again, from the cache
    assert drops.by_reason == {"unsigned": 1, "signature": 6}
    assert "not signed by the CA" in drops.last_error
    # and the owner's next command still passes
    p = _command(8, cid)
    assert _check(verifier, KEYS.command, p, a.attachment(KEYS.command, p)) and verifier.accepted == 2


def test_a_certificate_over_its_budget_is_dropped_before_its_signature_is_checked(certs):
    from hal.runtime.inbox import Budget
    from hal.runtime.signing import NEW_CERTIFICATE_BUDGET, SignatureVerifier, pack_attachment

    now = [100.0]
    drops = DropCounters()
    from cryptography import x509

    ca = x509.load_pem_x509_certificate((certs / "ca.pem").read_bytes())
    verifier = SignatureVerifier(ca, drops, budget=Budget(rate=10.0, burst=5.0), monotonic=lambda: now[0])
    a, b = _signer(certs, "controller-a"), _signer(certs, "controller-b")
    a_id, b_id = a.instance_id("aa"), b.instance_id("bb")
    checked = []
    real_check = verifier._certificate
    verifier._certificate = lambda der: checked.append(der) or real_check(der)  # counts what reaches the costly checks
    forged = _command(1, a_id, v=0.5)  # a payload the signature below does not cover
    attachment = a.attachment(KEYS.command, _command(1, a_id))
    for _ in range(50):  # a flood of well-formed messages, badly signed, under a valid certificate
        assert not _check(verifier, KEYS.command, forged, attachment)
    assert drops.by_reason == {"signature": 5, "rate_signer": 45} and len(checked) == 5
    for seq in range(1, 4):  # another certificate's budget is its own
        p = _command(seq, b_id)
        assert _check(verifier, KEYS.command, p, b.attachment(KEYS.command, p))
    now[0] += 1.0  # the flooding certificate's budget refills at its rate: 10 more
    p = _command(2, a_id)
    assert _check(verifier, KEYS.command, p, a.attachment(KEYS.command, p))
    # certificates never seen before: at most NEW_CERTIFICATE_BUDGET checked against the CA together
    before = dict(drops.by_reason)
    for k in range(100):
        assert not _check(verifier, KEYS.command, p, pack_attachment(b"\0" * 64, b"not a certificate %d" % k))
    assert drops.by_reason["signature"] - before["signature"] == NEW_CERTIFICATE_BUDGET.burst
    assert drops.by_reason["rate_signer"] - before["rate_signer"] == 100 - NEW_CERTIFICATE_BUDGET.burst
    p = _command(5, b_id)  # a certificate verified before waits for none of them
    assert _check(verifier, KEYS.command, p, b.attachment(KEYS.command, p))


def test_a_certificate_speaks_only_for_the_ids_it_names(certs):
    """controller-b cannot sign for controller-a's id (armed or not), nor for a bare session
    id; a certificate that is not a controller's (vision, router) signs for nothing."""
    from hal.runtime.signing import MessageSigner, SigningError

    verifier, drops = _verifier(certs)
    a, b = _signer(certs, "controller-a"), _signer(certs, "controller-b")
    owner = a.instance_id("feed")
    for cid in (owner, "feed", "controller-a", "controller-b", "controller-a.feed.x", "controller.feed"):
        p = _command(1, cid)
        assert not _check(verifier, KEYS.command, p, b.attachment(KEYS.command, p)), cid
    assert drops.by_reason == {"signer": 6}
    assert "is not named by certificate controller-b" in drops.last_error
    # vision's and the router's keys: refused as signers even with the ids of their own names
    from forgery import key_signer

    for identity in ("vision", "router"):
        with pytest.raises(SigningError, match="not 'controller'"):
            MessageSigner.load(certs, identity)
        forger = key_signer(certs, identity)
        for cid in (owner, f"{identity}.feed"):
            p = ArmRequest(1, 0.0, cid).encode()
            assert not _check(verifier, KEYS.arm_request, p, forger.attachment(KEYS.arm_request, p), ArmRequest)
    assert drops.by_reason["signer"] == 10 and "is not a controller's" in drops.last_error
    # the default controller certificate is named "controller"
    c = _signer(certs, "controller")
    p = _command(1, c.instance_id("beef"))
    assert c.name == "controller" and _check(verifier, KEYS.command, p, c.attachment(KEYS.command, p))


def test_a_replayed_or_reordered_message_is_refused_per_key_and_id(certs):
    verifier, drops = _verifier(certs)
    a = _signer(certs, "controller-a")
    cid = a.instance_id("01")
    sent = {seq: _command(seq, cid) for seq in (1, 2, 3)}
    atts = {seq: a.attachment(KEYS.command, p) for seq, p in sent.items()}
    assert _check(verifier, KEYS.command, sent[2], atts[2])
    assert not _check(verifier, KEYS.command, sent[2], atts[2])  # the same message again
    assert not _check(verifier, KEYS.command, sent[1], atts[1])  # an older one
    assert _check(verifier, KEYS.command, sent[3], atts[3])
    assert drops.by_reason == {"replay": 2} and "a replay refused" in drops.last_error
    # arm requests count their own seq (another key), another session its own (another id)
    req = ArmRequest(1, 0.0, cid).encode()
    assert _check(verifier, KEYS.arm_request, req, a.attachment(KEYS.arm_request, req), ArmRequest)
    other = _command(1, a.instance_id("02"))
    assert _check(verifier, KEYS.command, other, a.attachment(KEYS.command, other))


def test_an_undecodable_payload_is_left_to_the_inbox_to_count(certs):
    verifier, drops = _verifier(certs)
    a = _signer(certs, "controller-a")
    junk = b"\x00not a message"
    assert _check(verifier, KEYS.command, junk, a.attachment(KEYS.command, junk))
    assert drops.total == 0


def test_an_expired_certificate_signs_nothing(certs):
    from hal.runtime.signing import SignatureVerifier

    drops = DropCounters()
    later = time.time() + 900 * 86400  # after the 825 days of validity
    verifier = SignatureVerifier.from_dir(certs, drops)
    verifier._clock = lambda: later
    a = _signer(certs, "controller-a")
    p = _command(1, a.instance_id("01"))
    assert not _check(verifier, KEYS.command, p, a.attachment(KEYS.command, p))
    assert drops.by_reason == {"signature": 1} and "outside its validity" in drops.last_error


def test_sign_and_verify_cost_per_command(certs):
    """The cost of a signature on the controller's side and of its check in the HAL's
    callback (the certificate cached), per command [µs]: back to back, faster than a
    certificate's budget allows (no controller sends at 1 kHz), so without it."""
    from hal.runtime.inbox import Budget
    from hal.runtime.signing import SignatureVerifier

    verifier = SignatureVerifier.from_dir(certs, DropCounters())
    verifier.budget = Budget(rate=1e9, burst=1e9)
    a = _signer(certs, "controller-a")
    cid = a.instance_id("cafe")
    sign_us, verify_us = [], []
    for seq in range(1, 401):
        p = _command(seq, cid)
        t0 = time.perf_counter()
        att = a.attachment(KEYS.command, p)
        t1 = time.perf_counter()
        assert _check(verifier, KEYS.command, p, att)
        t2 = time.perf_counter()
        sign_us.append((t1 - t0) * 1e6)
        verify_us.append((t2 - t1) * 1e6)
    sign, verify = statistics.median(sign_us), statistics.median(verify_us)
    print(f"per command: sign {sign:.0f} µs, verify {verify:.0f} µs (median of 400), attachment {len(att)} bytes")
    assert len(att) < 1024
    assert sign + verify < 5000  # far under one 10 ms control period, even on a loaded host


def test_certs_issue_the_router_only_when_asked_and_one_key_per_controller(tmp_path, capsys):
    import argparse

    from cryptography import x509
    from cryptography.x509.oid import NameOID

    from hal.runtime import certs as certs_cli

    def run(*argv):
        parser = argparse.ArgumentParser()
        certs_cli.add_arguments(parser)
        return certs_cli.run(parser.parse_args(list(argv)))

    out = tmp_path / "c"
    assert run("--output", str(out)) == 0
    assert {p.stem for p in out.glob("*.pem")} == {"ca", "hal", "camera", "vision", "controller", "monitor"}
    assert not (out / "zenohd-router.json5").exists()
    assert run("--output", str(out), "--identity", "hal", "--controller", "left", "--controller", "right", "--router") == 0
    assert (out / "router.pem").exists() and (out / "zenohd-router.json5").exists()
    keys = set()
    for name in ("controller", "controller-left", "controller-right"):
        cert = x509.load_pem_x509_certificate((out / f"{name}.pem").read_bytes())
        assert cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value == "controller"  # what the access rules match
        assert cert.subject.get_attributes_for_oid(NameOID.PSEUDONYM)[0].value == name  # what names its ids
        keys.add((out / f"{name}.key").read_bytes())
    assert len(keys) == 3
    capsys.readouterr()
    for bad in (["--controller", "x" * 17], ["--controller", "a.b"], ["--identity", "controller-"]):
        assert run("--output", str(out), *bad) == 2, bad
        assert f"{bad[0]}: " in capsys.readouterr().err


def test_the_router_relays_only_for_programs_behind_a_router():
    from hal.runtime.access import access_control_rules

    def router_may_put(acl, key):
        import zenoh

        allowed = {r["id"] for p in acl["policies"] if "router" in p["subjects"] for r in acl["rules"] if r["id"] in p["rules"]}
        return any(
            r["id"] in allowed and r["permission"] == "allow" and "put" in r["messages"] and any(zenoh.KeyExpr(k).includes(zenoh.KeyExpr(key)) for k in r["key_exprs"])
            for r in acl["rules"]
        )

    assert not router_may_put(access_control_rules(KEYS), KEYS.command)
    assert router_may_put(access_control_rules(KEYS, relay=True), KEYS.command)


def test_a_signer_s_id_is_a_valid_liveliness_token_chunk(certs):
    from hal.runtime.keys import InvalidRobotName

    cid = _signer(certs, "controller-a").instance_id("1f2e3d4c5b6a79880123456789abcdef")
    key = KEYS.instance_alive("controller", cid)
    assert KEYS.instance_of("controller", key) == cid and len(cid.encode()) <= 64
    with pytest.raises(InvalidRobotName):
        KEYS.instance_alive("controller", "a.b.c")

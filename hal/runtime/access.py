"""TLS with mutual authentication, and Zenoh access-control rules for vservo.

``vservo certs`` (:mod:`hal.runtime.certs`) writes a certificate authority and one certificate per
program identity, with the identity as the certificate's common name (CN). With
``--tls DIR`` every program:

- talks only over ``tls/`` links, presents its own certificate and accepts only peers
  whose certificate the CA signed (mutual TLS: a session without a vservo certificate
  cannot even connect);
- applies the access-control rules of :func:`access_control_rules` to what it receives
  (ingress), keyed by the CN of the peer the message came from. The default is **deny**;
  each identity may publish (``put``), declare liveliness tokens and answer queries
  (``declare_queryable``: the simulated camera's ``camera/reference``) only on the keys
  its program owns:

  | identity | may publish on |
  |---|---|
  | ``hal`` | ``hal/**``, ``camera/**`` (the simulated camera), ``alive/hal``, ``hal/health`` |
  | ``camera`` | ``camera/**``, ``alive/camera`` |
  | ``vision`` | ``vision/**``, ``alive/vision`` |
  | ``controller`` | ``controller/**`` but ``controller/takeover`` (commands, arm requests, status), ``alive/controller``, ``alive/controller/<id>`` |
  | ``monitor`` | nothing (``vservo status``, the demo's recorder: subscribe only) |
  | ``router`` | through a router only (``relay``: the programs in client mode, and the router itself): everything it relays; peer to peer: nothing |

  Every authenticated identity may declare subscribers and query liveliness. Every
  controller certificate has the common name ``controller`` (``vservo certs --controller NAME``
  gives each controller instance its own key, its name ``controller-NAME`` in the subject's
  pseudonym), so the rules cover them all.

  A router relays the others' messages on its own link, so the rules of a program behind it
  see them all as the router's: they cannot tell who published a relayed message. What moves
  the arm is therefore also signed end to end (:mod:`hal.runtime.signing`): even a router, or
  another controller's certificate, cannot forge a controller's commands.

  A deliberate handover of an armed arm (``vservo controller --takeover``) is a request on
  ``controller/takeover``, which no identity may publish unless the rules name it
  (``takeover=("controller",)``: ``vservo hal --tls DIR --acl-allow-takeover controller``,
  and the same in a router's rules): under TLS a takeover is refused by default.

So only a controller's identity can make the arm move, and only the HAL's identity can
publish joint state. Zenoh's ACL subject matching uses ``cert_common_names``
(zenoh 1.x ``access_control`` configuration: ``rules``, ``subjects``, ``policies``).
"""

from __future__ import annotations

from pathlib import Path

from hal.runtime.keys import Keys

#: identity -> key suffixes (under vservo/<robot>/) its program may publish on
PUBLISHERS: dict[str, tuple[str, ...]] = {
    "hal": ("hal/**", "camera/**"),
    "camera": ("camera/**",),
    "vision": ("vision/**",),
    "controller": ("controller/**",),
    "monitor": (),
}
#: the identity of the controllers' certificates (their common name)
CONTROLLER = "controller"
#: the identity of a router's certificate
ROUTER = "router"
#: every identity the rules name
IDENTITIES: tuple[str, ...] = (*PUBLISHERS, ROUTER)

_ALL_MESSAGES = [
    "put",
    "delete",
    "declare_subscriber",
    "query",
    "reply",
    "declare_queryable",
    "liveliness_token",
    "liveliness_query",
    "declare_liveliness_subscriber",
]
_DECLARATIONS = ["declare_subscriber", "query", "reply", "declare_liveliness_subscriber", "liveliness_query"]


class MissingCertificate(FileNotFoundError):
    """``path`` is missing from the certificate directory; run ``vservo certs``."""

    def __init__(self, path: Path, identity: str) -> None:
        self.path = path
        self.identity = identity
        super().__init__(f"{path} not found: create the certificates with `vservo certs --output {path.parent}`, or this one with `vservo certs --output {path.parent} --identity {identity}` (identity {identity!r})")


def is_controller_identity(identity: str) -> bool:
    """Whether certificate ``identity`` (a file name of ``vservo certs``) is a controller's:
    ``controller`` or ``controller-NAME``."""
    return identity == CONTROLLER or identity.startswith(CONTROLLER + "-")


def access_control_rules(keys: Keys, takeover: tuple[str, ...] = (), *, relay: bool = False) -> dict:
    """The zenoh ``access_control`` section for robot ``keys.robot`` (default deny);
    ``takeover``: the identities that may also publish takeover requests; ``relay``: the
    program talks through a router (client mode, or the router itself), whose identity may
    then publish whatever it relays (peer to peer it may publish nothing)."""
    root = keys.root
    rules: list[dict] = [
        {"id": "egress", "permission": "allow", "flows": ["egress"], "messages": _ALL_MESSAGES, "key_exprs": [f"{root}/**"]},
        {"id": "declarations", "permission": "allow", "flows": ["ingress"], "messages": _DECLARATIONS, "key_exprs": [f"{root}/**"]},
    ]
    subjects: list[dict] = [{"id": "authenticated"}]
    policies: list[dict] = [{"rules": ["egress", "declarations"], "subjects": ["authenticated"]}]
    if relay:
        rules.append({"id": "relay", "permission": "allow", "flows": ["ingress"], "messages": _ALL_MESSAGES, "key_exprs": [f"{root}/**"]})
        subjects.append({"id": ROUTER, "cert_common_names": [ROUTER]})
        policies.append({"rules": ["relay"], "subjects": [ROUTER]})
    for identity, suffixes in PUBLISHERS.items():
        own = [keys.alive(identity), f"{keys.alive(identity)}/*", keys.health(identity)] + [f"{root}/{s}" for s in suffixes]
        rules.append(
            {
                "id": f"publish-{identity}",
                "permission": "allow",
                "flows": ["ingress"],
                "messages": ["put", "delete", "liveliness_token", "declare_queryable"],
                "key_exprs": own,
            }
        )
        subjects.append({"id": identity, "cert_common_names": [identity]})
        policies.append({"rules": [f"publish-{identity}"], "subjects": [identity]})
    # controller/** above covers controller/takeover: deny it to all but the named identities
    # (in zenoh's ACL a matching deny rule wins over an allow)
    rules.append({"id": "takeover-deny", "permission": "deny", "flows": ["ingress"], "messages": ["put", "delete"], "key_exprs": [keys.takeover_request]})
    denied = [i for i in PUBLISHERS if i not in takeover]
    if denied:
        policies.append({"rules": ["takeover-deny"], "subjects": denied})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}


def certificate_paths(tls_dir: Path, identity: str) -> dict[str, Path]:
    """Paths of the CA certificate, and of ``identity``'s certificate and key, in ``tls_dir``."""
    paths = {"ca": tls_dir / "ca.pem", "certificate": tls_dir / f"{identity}.pem", "key": tls_dir / f"{identity}.key"}
    for path in paths.values():
        if not path.is_file():
            raise MissingCertificate(path, identity)
    return paths


def tls_settings(tls_dir: Path, identity: str, *, keys_robot: str = "arm", acl: bool = True, takeover: tuple[str, ...] = (), relay: bool = False) -> dict[str, object]:
    """Zenoh config entries (key -> JSON value) for mutual TLS as ``identity``, and the ACL
    (``relay``: through a router, see :func:`access_control_rules`)."""
    p = certificate_paths(Path(tls_dir).resolve(), identity)
    out: dict[str, object] = {
        "transport/link/tls": {
            "root_ca_certificate": str(p["ca"]),
            "listen_private_key": str(p["key"]),
            "listen_certificate": str(p["certificate"]),
            "enable_mtls": True,
            "connect_private_key": str(p["key"]),
            "connect_certificate": str(p["certificate"]),
            "verify_name_on_connect": True,
        }
    }
    if acl:
        out["access_control"] = access_control_rules(Keys(keys_robot), takeover, relay=relay)
    return out

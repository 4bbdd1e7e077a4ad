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
  | ``router`` | everything (a ``zenohd`` router relays the others; it enforces the same rules on its own links) |

  Every authenticated identity may declare subscribers and query liveliness.

  A deliberate handover of an armed arm (``vservo controller --takeover``) is a request on
  ``controller/takeover``, which no identity may publish unless the rules name it
  (``takeover=("controller",)``: ``vservo hal --tls DIR --acl-allow-takeover controller``,
  and the same in a router's rules): under TLS a takeover is refused by default.

So only the controller's identity can make the arm move, and only the HAL's identity can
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
IDENTITIES: tuple[str, ...] = (*PUBLISHERS, "router")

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
        super().__init__(f"{path} not found: create the certificates with `vservo certs --out {path.parent}` (identity {identity!r})")


def access_control_rules(keys: Keys, takeover: tuple[str, ...] = ()) -> dict:
    """The zenoh ``access_control`` section for robot ``keys.robot`` (default deny);
    ``takeover``: the identities that may also publish takeover requests."""
    root = keys.root
    rules: list[dict] = [
        {"id": "egress", "permission": "allow", "flows": ["egress"], "messages": _ALL_MESSAGES, "key_exprs": [f"{root}/**"]},
        {"id": "declarations", "permission": "allow", "flows": ["ingress"], "messages": _DECLARATIONS, "key_exprs": [f"{root}/**"]},
        {"id": "relay", "permission": "allow", "flows": ["ingress"], "messages": _ALL_MESSAGES, "key_exprs": [f"{root}/**"]},
    ]
    subjects: list[dict] = [{"id": "authenticated"}, {"id": "router", "cert_common_names": ["router"]}]
    policies: list[dict] = [
        {"rules": ["egress", "declarations"], "subjects": ["authenticated"]},
        {"rules": ["relay"], "subjects": ["router"]},
    ]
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


def tls_settings(tls_dir: Path, identity: str, *, keys_robot: str = "arm", acl: bool = True, takeover: tuple[str, ...] = ()) -> dict[str, object]:
    """Zenoh config entries (key -> JSON value) for mutual TLS as ``identity``, and the ACL."""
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
        out["access_control"] = access_control_rules(Keys(keys_robot), takeover)
    return out

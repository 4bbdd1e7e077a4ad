"""The Zenoh runtime every vservo program runs on; it imports nothing else of vservo.

- :mod:`~hal.runtime.codec`: the binary codec of messages (each package declares its own
  message module, which registers itself; generic readers find them through the
  ``vservo.messages`` entry points);
- :mod:`~hal.runtime.keys`: the key expressions; :mod:`~hal.runtime.config`: Zenoh
  configuration (multicast scouting off, explicit endpoints) and the shipped
  ``zenoh_*.json5`` files; :mod:`~hal.runtime.access`, :mod:`~hal.runtime.certs`: TLS and
  access control; :mod:`~hal.runtime.signing`: the signed commands under TLS;
- :mod:`~hal.runtime.node`: the node runtime (loop clock, inboxes, health, signals) and
  :mod:`~hal.runtime.health`; :mod:`~hal.runtime.processes`: starting programs as
  subprocesses (the demo, the tests, the benches).
"""

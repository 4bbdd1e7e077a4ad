"""Large messages (images) written straight into a Zenoh shared-memory buffer
(:class:`ShmWriter`, zero-copy on one host), for :meth:`hal.runtime.node.NodeRuntime.publish`."""

from __future__ import annotations

import logging

import zenoh

from hal.runtime.errors import zenoh_error_text

log = logging.getLogger("vservo")


#: messages at least this large [bytes] go through :class:`ShmWriter` (images; the
#: few-hundred-byte control messages gain nothing from it)
SHM_MIN_BYTES = 16 << 10
#: size of a program's shared-memory pool [bytes]: a few frames of the largest image
#: published (at least this much)
SHM_POOL_BYTES = 32 << 20
#: frames the pool holds (frames still read by a subscriber are not reused)
SHM_POOL_FRAMES = 8


class ShmWriter:
    """Writes payloads into buffers of one Zenoh shared-memory pool (zero-copy on one host).

    The pool is made on the first :meth:`buffer` call, big enough for
    :data:`SHM_POOL_FRAMES` payloads of that size (at least :data:`SHM_POOL_BYTES`).
    :meth:`buffer` returns None — the caller then puts the plain bytes — when this Zenoh
    build has no shared memory, the pool cannot be made (no ``/dev/shm``), the payload is
    over half the pool, or the pool is full even after collecting the buffers no subscriber
    holds any more (each counted in ``fallbacks``; a missing shared memory is logged once
    and kept in ``unavailable``)."""

    def __init__(self, program: str) -> None:
        self.program = program
        self._provider = None
        self._policy = None
        self._pool_bytes = 0
        self.unavailable = ""
        self.written = 0
        self.fallbacks = 0

    def _open(self, size: int):
        try:
            from zenoh import shm
        except ImportError as exc:
            return self._give_up(f"this Zenoh build has no shared memory ({exc})")
        pool = max(SHM_POOL_BYTES, SHM_POOL_FRAMES * size)
        try:
            self._provider = shm.ShmProvider.default_backend(pool)
        except zenoh.ZError as exc:
            return self._give_up(f"cannot make a {pool >> 20} MiB shared-memory pool: {zenoh_error_text(exc)}")
        self._pool_bytes = pool
        self._policy = shm.GarbageCollect()
        return self._provider

    def _give_up(self, reason: str) -> None:
        self.unavailable = reason
        log.warning("%s: %s; images go the plain way", self.program, reason)

    def buffer(self, parts: list, size: int):
        """A shared-memory buffer holding the concatenation of ``parts`` (``size`` bytes in
        all), or None (see the class docstring)."""
        if self.unavailable:
            self.fallbacks += 1
            return None
        provider = self._provider or self._open(size)
        if provider is None or size > self._pool_bytes // 2:
            self.fallbacks += 1
            return None
        try:
            buf = provider.alloc(size, policy=self._policy)
        except zenoh.ZError:  # full: every buffer still held by a subscriber
            self.fallbacks += 1
            return None
        pos = 0
        small: list = []  # consecutive small parts: one copy into the buffer for all of them
        for part in parts:
            n = part.nbytes if type(part) is memoryview else len(part)
            if n < SHM_MIN_BYTES:
                small.append(part)
                continue
            if small:
                pos = self._write(buf, pos, b"".join(small))
                small = []
            pos = self._write(buf, pos, part if type(part) in (bytes, bytearray) else bytes(part))
        if small:
            pos = self._write(buf, pos, b"".join(small))
        self.written += 1
        return buf

    @staticmethod
    def _write(buf, pos: int, data: bytes) -> int:
        end = pos + len(data)
        buf[pos:end] = data
        return end

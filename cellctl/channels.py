"""Non-blocking, bounded inter-process channels on shared memory.

A :class:`Channel` is a ring of fixed-size slots in a shared-memory block. Messages are pickled
into a slot; ``put`` never waits for the reader and a full ring overwrites (drops) the oldest
unread message and counts it. The reader only ever polls: ``poll()`` returns what arrived since
the last poll, ``poll_latest()`` only the newest (older ones count as superseded, not dropped).

One consumer per channel. Several producers are allowed when the channel is created with
``writers="many"`` (a lock serialises the writers only — the reader never takes it); the
control loop's own outgoing channels are single-writer and lock-free.

Torn reads are detected with a per-slot sequence number that the writer clears before and sets
after copying the payload (a seqlock); the reader checks it before and after its copy. This
relies on the store and load ordering of x86-64 (TSO), the platform cellctl targets.

Handles pickle: pass a :class:`Channel` to a ``multiprocessing`` (spawn) child as an argument and
the child attaches to the same memory. The process that created a channel owns the memory and
unlinks it in :meth:`Channel.unlink` (or at its exit).
"""

from __future__ import annotations

import mmap
import multiprocessing
import os
import pickle
import secrets
import tempfile
import weakref
from dataclasses import dataclass
from pathlib import Path
from typing import Any

_SHM_DIR = Path("/dev/shm") if Path("/dev/shm").is_dir() else Path(tempfile.gettempdir())


class ChannelError(RuntimeError):
    """A message could not be sent (too large for a slot, or the writers' lock is stuck)."""


class SharedBlock:
    """A named block of shared memory (a file under /dev/shm), mapped read-write.

    The creating process owns the file and removes it in :meth:`unlink` or at its exit; an
    attached copy (unpickled in another process) never removes it. Unlike
    ``multiprocessing.shared_memory`` on Python 3.11 this does not register attached blocks with
    a resource tracker that would unlink them when the attaching process exits.
    """

    def __init__(self, path: Path, size: int, owner: bool) -> None:
        self.path = path
        self.size = size
        self.owner = owner
        fd = os.open(path, os.O_RDWR)
        try:
            self.mmap = mmap.mmap(fd, size)
        finally:
            os.close(fd)
        self._finalizer = weakref.finalize(self, _remove, str(path)) if owner else None

    @classmethod
    def create(cls, size: int, prefix: str = "cellctl") -> SharedBlock:
        """Create a zero-filled block of ``size`` bytes."""
        if size <= 0:
            raise ValueError(f"shared block size must be positive, got {size}")
        path = _SHM_DIR / f"{prefix}-{os.getpid()}-{secrets.token_hex(6)}"
        fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_RDWR, 0o600)
        try:
            os.ftruncate(fd, size)
        finally:
            os.close(fd)
        return cls(path, size, owner=True)

    @classmethod
    def attach(cls, path: str, size: int) -> SharedBlock:
        """Map an existing block (created by another process)."""
        try:
            return cls(Path(path), size, owner=False)
        except FileNotFoundError:
            raise ChannelError(f"shared memory {path} does not exist (its creator has exited?)") from None

    def __reduce__(self):
        return (SharedBlock.attach, (str(self.path), self.size))

    def unlink(self) -> None:
        """Remove the name (owner only); mappings stay valid until closed."""
        if self._finalizer is not None:
            self._finalizer()


def _remove(path: str) -> None:
    try:
        os.unlink(path)
    except FileNotFoundError:
        pass


# Header words (int64) of a channel block.
_HEAD, _TAIL, _DROPPED, _REJECTED, _SUPERSEDED, _READ = range(6)
_HEADER_WORDS = 8


@dataclass(frozen=True)
class ChannelStats:
    """Counters of one channel since it was created."""

    name: str
    slots: int
    slot_bytes: int
    written: int  # messages put
    read: int  # messages delivered to the reader
    dropped: int  # unread messages overwritten because the ring was full
    superseded: int  # older messages skipped by poll_latest
    rejected: int  # puts refused (message larger than a slot)
    pending: int  # written, not yet consumed (at most ``slots``)


class Channel:
    """A bounded, drop-oldest, poll-only message ring between processes.

    ``Channel.create("mailbox", slots=64, slot_bytes=8192, writers="many")``; pass the object to
    child processes. Values must pickle into ``slot_bytes - 0`` bytes.
    """

    def __init__(self, name: str, block: SharedBlock, slots: int, slot_bytes: int, lock: Any = None) -> None:
        self.name = name
        self.slots = slots
        self.slot_bytes = slot_bytes
        self._block = block
        self._lock = lock
        words = _HEADER_WORDS + 2 * slots
        view = memoryview(block.mmap)
        self._words = view[: 8 * words].cast("q")
        self._data = view[8 * words :]
        self._seq_base = _HEADER_WORDS
        self._len_base = _HEADER_WORDS + slots

    @classmethod
    def create(cls, name: str, slots: int = 64, slot_bytes: int = 4096, writers: str = "one") -> Channel:
        """A new channel. ``writers``: "one" (lock-free) or "many" (writers share a lock)."""
        if slots < 1 or slot_bytes < 16:
            raise ValueError(f"channel {name!r}: need slots >= 1 and slot_bytes >= 16")
        if writers not in ("one", "many"):
            raise ValueError(f"channel {name!r}: writers must be 'one' or 'many', not {writers!r}")
        size = 8 * (_HEADER_WORDS + 2 * slots) + slots * slot_bytes
        block = SharedBlock.create(size, prefix=f"cellctl-ch-{name}")
        lock = multiprocessing.get_context("spawn").Lock() if writers == "many" else None
        channel = cls(name, block, slots, slot_bytes, lock)
        for slot in range(slots):
            channel._words[channel._seq_base + slot] = -1
        return channel

    def __reduce__(self):
        return (Channel, (self.name, self._block, self.slots, self.slot_bytes, self._lock))

    # -- writer side ---------------------------------------------------------------------
    def put(self, message: Any) -> bool:
        """Send one message without waiting for the reader; False if it dropped the oldest.

        Raises :class:`ChannelError` when the pickled message does not fit a slot.
        """
        payload = pickle.dumps(message, protocol=pickle.HIGHEST_PROTOCOL)
        return self.put_bytes(payload)

    def put_bytes(self, payload: bytes) -> bool:
        """Send an already-pickled message (see :meth:`put`)."""
        if len(payload) > self.slot_bytes:
            self._words[_REJECTED] += 1  # racy across writers; a counter for reports only
            raise ChannelError(
                f"channel {self.name!r}: message of {len(payload)} bytes exceeds the slot size of "
                f"{self.slot_bytes} bytes"
            )
        if self._lock is None:
            return self._write(payload)
        if not self._lock.acquire(timeout=0.1):
            raise ChannelError(f"channel {self.name!r}: writers' lock held for more than 0.1 s")
        try:
            return self._write(payload)
        finally:
            self._lock.release()

    def _write(self, payload: bytes) -> bool:
        words = self._words
        k = words[_HEAD]
        slot = k % self.slots
        kept = k - words[_TAIL] < self.slots
        if not kept:
            words[_DROPPED] += 1
        words[self._seq_base + slot] = -1
        words[self._len_base + slot] = len(payload)
        offset = slot * self.slot_bytes
        self._data[offset : offset + len(payload)] = payload
        words[self._seq_base + slot] = k
        words[_HEAD] = k + 1
        return kept

    # -- reader side (one consumer) ------------------------------------------------------------
    def poll(self, max_messages: int | None = None) -> list[Any]:
        """Messages that arrived since the last poll, oldest first; never blocks."""
        return [pickle.loads(p) for p in self.poll_bytes(max_messages)]

    def poll_bytes(self, max_messages: int | None = None) -> list[bytes]:
        """Like :meth:`poll` but returns the pickled payloads."""
        words = self._words
        head = words[_HEAD]
        tail = max(words[_TAIL], head - self.slots)
        if max_messages is not None:
            head = min(head, tail + max_messages)
        out = []
        for k in range(tail, head):
            payload = self._read_slot(k)
            if payload is not None:
                out.append(payload)
        words[_TAIL] = head
        words[_READ] += len(out)
        return out

    def poll_latest(self) -> Any | None:
        """The newest message since the last poll (None if none); older ones are skipped."""
        words = self._words
        head = words[_HEAD]
        tail = max(words[_TAIL], head - self.slots)
        for k in range(head - 1, tail - 1, -1):
            payload = self._read_slot(k)
            if payload is not None:
                words[_SUPERSEDED] += k - tail
                words[_TAIL] = head
                words[_READ] += 1
                return pickle.loads(payload)
        words[_TAIL] = head
        return None

    def _read_slot(self, k: int) -> bytes | None:
        slot = k % self.slots
        words = self._words
        if words[self._seq_base + slot] != k:
            return None  # overwritten after we read the head: counted as dropped by the writer
        length = words[self._len_base + slot]
        offset = slot * self.slot_bytes
        payload = bytes(self._data[offset : offset + length])
        if words[self._seq_base + slot] != k:
            return None
        return payload

    # -- both ----------------------------------------------------------------------------
    def stats(self) -> ChannelStats:
        words = self._words
        head, tail = words[_HEAD], words[_TAIL]
        return ChannelStats(
            name=self.name,
            slots=self.slots,
            slot_bytes=self.slot_bytes,
            written=head,
            read=words[_READ],
            dropped=words[_DROPPED],
            superseded=words[_SUPERSEDED],
            rejected=words[_REJECTED],
            pending=min(head - tail, self.slots),
        )

    @property
    def dropped(self) -> int:
        return self._words[_DROPPED]

    def unlink(self) -> None:
        """Remove the shared memory's name (creator only; a no-op elsewhere)."""
        self._block.unlink()

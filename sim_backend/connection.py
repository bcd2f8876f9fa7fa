"""One client socket on the simulator's reactor: non-blocking receive, buffered send, close.

The Dashboard and script servers build their line protocols on this; the service that owns a
connection keeps it in ``service.connections`` and ``service.reactor``.
"""

from __future__ import annotations

import logging
import socket
from typing import Any

log = logging.getLogger("sim_backend.connection")


class ReactorConnection:
    def __init__(self, service: Any, sock: socket.socket, addr: Any) -> None:
        self.service, self.sock, self.addr = service, sock, addr
        self.out = bytearray()
        self.closed = False

    def receive(self, size: int) -> bytes | None:
        """What the socket holds now (``b""`` at end of stream); None when nothing or on error (closed)."""
        try:
            return self.sock.recv(size)
        except (BlockingIOError, InterruptedError):
            return None
        except OSError as exc:
            self.close(f"receive failed: {exc}")
            return None

    def finished(self) -> bool:
        """True when the connection should close once its output is sent."""
        return False

    def on_writable(self) -> None:
        if self.closed:
            return
        if self.out:
            try:
                sent = self.sock.send(self.out)
                del self.out[:sent]
            except (BlockingIOError, InterruptedError):
                pass
            except OSError as exc:
                self.close(f"send failed: {exc}")
                return
        if self.finished():
            self.close("quit")
            return
        self.service.reactor.want_write(self.sock, self, bool(self.out))

    def close(self, reason: str) -> None:
        if self.closed:
            return
        self.closed = True
        log.info("%r closed: %s", self, reason)
        self.service.reactor.unregister(self.sock)
        if self in self.service.connections:
            self.service.connections.remove(self)
        try:
            self.sock.close()
        except OSError:
            pass

"""Deliver a URScript program over a script port (30001 primary, 30002 secondary, 30003 real-time).

The controller reads the text; it discards a script if the socket closes before it has read it,
so the connection stays open until the caller has confirmed that the program runs (rtde.md §12.1).
The ports stream robot state (binary); we drain and discard it so the controller never blocks.
"""

from __future__ import annotations

import contextlib
import select
import socket

from cellctl.driver.program import check_script_layout


class ScriptUploadError(RuntimeError):
    """The script port refused the connection or the program text."""


class ScriptConnection:
    """An open script-port connection that has sent one program."""

    def __init__(self, sock: socket.socket, port: int) -> None:
        self._sock: socket.socket | None = sock
        self.port = port
        self.received = 0  # bytes the controller streamed back (state, or an error text on a simulator)
        self._head = bytearray()  # the first bytes, kept for a diagnostic

    def drain(self) -> None:
        """Read and discard what the controller has sent so far (never blocks)."""
        sock = self._sock
        while sock is not None:
            readable, _, _ = select.select([sock], [], [], 0)
            if not readable:
                return
            try:
                data = sock.recv(65536)
            except OSError:
                self.close()
                return
            if not data:
                self.close()
                return
            self.received += len(data)
            if len(self._head) < 512:
                self._head += data[: 512 - len(self._head)]

    def text_reply(self) -> str:
        """Printable text the port sent back (a simulator explains a refusal this way), else ''."""
        head = bytes(self._head)
        if not head or any(b < 9 or (13 < b < 32) for b in head):
            return ""
        return head.decode("ascii", "replace").strip()

    @property
    def closed_by_peer(self) -> bool:
        return self._sock is None

    def close(self) -> None:
        sock, self._sock = self._sock, None
        if sock is not None:
            with contextlib.suppress(OSError):
                sock.close()


def upload_script(host: str, port: int, text: str, *, timeout_s: float) -> ScriptConnection:
    """Connect to ``host:port`` and send ``text`` (layout-checked first); the connection stays open."""
    check_script_layout(text)
    payload = text if text.endswith("\n") else text + "\n"
    try:
        sock = socket.create_connection((host, port), timeout=timeout_s)
    except TimeoutError:
        raise ScriptUploadError(f"script port {host}:{port} did not answer within {timeout_s} s") from None
    except OSError as exc:
        raise ScriptUploadError(
            f"cannot connect to the script port {host}:{port}: {exc.strerror or exc}; on PolyScope 5.10+ enable the "
            "Primary/Secondary Client Interfaces (Settings → Security → Services)"
        ) from None
    try:
        sock.sendall(payload.encode("ascii"))
    except OSError as exc:
        sock.close()
        raise ScriptUploadError(f"sending the program to {host}:{port} failed: {exc}") from None
    return ScriptConnection(sock, port)

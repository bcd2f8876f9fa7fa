"""One thread that owns the simulated controller: the 2 ms cycle and every socket.

The thread steps :class:`SimArm` on absolute deadlines (``deadline += period``, never
"sleep one period"), and between deadlines waits in ``select`` on all sockets with the time left
to the next deadline as timeout (``SelectSelector``: microsecond timeouts; epoll rounds to ms).
Sockets are non-blocking, so no client can stall the cycle. Everything touching the arm runs on
this thread, so nothing needs a lock; other threads hand work over with :meth:`Reactor.call`.

If the thread falls behind (a loaded machine), it runs the missed cycles back to back, at most
``max_catch_up_cycles`` of them; beyond that it drops the lost time (the controller's clock then
lags the wall clock) rather than burst through it, and counts the dropped cycles.
"""

from __future__ import annotations

import logging
import queue
import selectors
import socket
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future
from typing import Any, Protocol

from sim_backend.arm import SimArm

log = logging.getLogger("sim_backend")


class Handler(Protocol):
    """A socket the reactor serves."""

    def on_readable(self) -> None: ...

    def on_writable(self) -> None: ...

    def close(self, reason: str) -> None: ...


class _Listener:
    def __init__(self, reactor: Reactor, sock: socket.socket, accept: Callable[[socket.socket, Any], None]) -> None:
        self.reactor, self.sock, self.accept = reactor, sock, accept

    def on_readable(self) -> None:
        try:
            conn, addr = self.sock.accept()
        except (BlockingIOError, InterruptedError):
            return
        conn.setblocking(False)
        conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        try:
            self.accept(conn, addr)
        except Exception:  # noqa: BLE001 - a bad accept must not stop the controller
            log.exception("accepting a connection on port %s failed", self.sock.getsockname()[1])
            conn.close()

    def on_writable(self) -> None:
        return

    def close(self, reason: str) -> None:
        self.reactor.unregister(self.sock)
        self.sock.close()


class _Waker:
    """A socket pair that makes ``select`` return when another thread hands over work."""

    def __init__(self) -> None:
        self.rx, self.tx = socket.socketpair()
        self.rx.setblocking(False)
        self.tx.setblocking(False)

    def wake(self) -> None:
        try:
            self.tx.send(b"\x00")
        except (BlockingIOError, OSError):
            pass  # already awake, or closing

    def on_readable(self) -> None:
        try:
            while self.rx.recv(4096):
                pass
        except (BlockingIOError, OSError):
            pass

    def on_writable(self) -> None:
        return

    def close(self, reason: str = "") -> None:
        self.rx.close()
        self.tx.close()


class Reactor:
    """The controller thread: cycles the arm on a real-time clock and serves sockets."""

    def __init__(self, arm: SimArm, *, max_catch_up_cycles: int = 5) -> None:
        self.arm = arm
        self.period_s = arm.period_s
        self.max_catch_up_cycles = max(1, int(max_catch_up_cycles))
        self._selector = selectors.SelectSelector()
        self._before_cycle: list[Callable[[], None]] = []
        self._after_cycle: list[Callable[[float], None]] = []
        self._calls: queue.SimpleQueue[tuple[Callable[[], Any], Future]] = queue.SimpleQueue()
        self._waker = _Waker()
        self._selector.register(self._waker.rx, selectors.EVENT_READ, self._waker)
        self._listeners: list[_Listener] = []
        self._thread: threading.Thread | None = None
        self._stopping = threading.Event()
        self._closed = False
        self.thread_ident: int | None = None
        # statistics
        self.cycles = 0
        self.late_cycles = 0  # cycles run after their deadline had passed by more than one period
        self.dropped_cycles = 0  # cycles given up when far behind
        self.max_lateness_s = 0.0

    # ------------------------------------------------------------------ set-up (before start)
    def listen(self, host: str, port: int, accept: Callable[[socket.socket, Any], None]) -> int:
        """Listen on ``host:port`` (0 = ephemeral); ``accept(sock, addr)`` gets each new connection."""
        sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            sock.bind((host, port))
        except OSError as exc:
            sock.close()
            raise OSError(exc.errno, f"cannot listen on {host}:{port}: {exc.strerror}") from None
        sock.listen(16)
        sock.setblocking(False)
        listener = _Listener(self, sock, accept)
        self._listeners.append(listener)
        self._selector.register(sock, selectors.EVENT_READ, listener)
        return int(sock.getsockname()[1])

    def before_cycle(self, hook: Callable[[], None]) -> None:
        """Run ``hook()`` before the arm steps (apply staged inputs)."""
        self._before_cycle.append(hook)

    def after_cycle(self, hook: Callable[[float], None]) -> None:
        """Run ``hook(now_s)`` after the arm stepped (send state)."""
        self._after_cycle.append(hook)

    # ------------------------------------------------------------------ sockets (reactor thread)
    def register(self, sock: socket.socket, handler: Handler, *, write: bool = False) -> None:
        events = selectors.EVENT_READ | (selectors.EVENT_WRITE if write else 0)
        self._selector.register(sock, events, handler)

    def want_write(self, sock: socket.socket, handler: Handler, write: bool) -> None:
        events = selectors.EVENT_READ | (selectors.EVENT_WRITE if write else 0)
        try:
            if self._selector.get_key(sock).events != events:
                self._selector.modify(sock, events, handler)
        except (KeyError, ValueError):
            pass  # already unregistered

    def unregister(self, sock: socket.socket) -> None:
        try:
            self._selector.unregister(sock)
        except (KeyError, ValueError):
            pass

    # ------------------------------------------------------------------ other threads
    def call(self, fn: Callable[[], Any]) -> Future:
        """Run ``fn()`` on the reactor thread (between cycles); the Future holds its result."""
        future: Future = Future()
        if self._thread is None or not self._thread.is_alive() or threading.get_ident() == self.thread_ident:
            try:  # not running, or already on the reactor thread: run now
                future.set_result(fn())
            except Exception as exc:  # noqa: BLE001 - handed to the caller
                future.set_exception(exc)
            return future
        self._calls.put((fn, future))
        self._waker.wake()
        return future

    def start(self) -> None:
        if self._thread is not None:
            raise RuntimeError("reactor already started")
        self._thread = threading.Thread(target=self._run, name="sim-controller", daemon=True)
        self._thread.start()

    def stop(self, timeout_s: float = 5.0) -> None:
        """Stop the thread and close every socket (idempotent)."""
        if self._closed:
            return
        self._closed = True
        self._stopping.set()
        self._waker.wake()
        if self._thread is not None and threading.get_ident() != self.thread_ident:
            self._thread.join(timeout_s)
        for key in list(self._selector.get_map().values()):
            handler = key.data
            if handler is not self._waker:
                try:
                    handler.close("simulator stopped")
                except Exception:  # noqa: BLE001
                    log.exception("closing a connection failed")
        self._waker.close()
        self._selector.close()
        while True:  # calls that will never run
            try:
                _fn, future = self._calls.get_nowait()
            except queue.Empty:
                break
            if future.set_running_or_notify_cancel():
                future.set_exception(RuntimeError("the simulator stopped before the call ran"))

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    # ------------------------------------------------------------------ the thread
    def _run(self) -> None:
        self.thread_ident = threading.get_ident()
        period = self.period_s
        deadline = time.perf_counter() + period
        while not self._stopping.is_set():
            now = time.perf_counter()
            if now >= deadline:
                deadline = self._cycles(now, deadline)
            timeout = deadline - time.perf_counter()
            try:
                events = self._selector.select(timeout if timeout > 0 else 0)
            except OSError:
                log.exception("select failed")
                events = []
            for key, mask in events:
                self._dispatch(key.data, mask)
            self._run_calls()

    def _cycles(self, now: float, deadline: float) -> float:
        """Run the cycles that are due; return the next deadline."""
        period = self.period_s
        due = int((now - deadline) / period) + 1
        lateness = now - deadline
        self.max_lateness_s = max(self.max_lateness_s, lateness)
        if due > 1:
            self.late_cycles += due - 1
        run = min(due, self.max_catch_up_cycles)
        for hook in self._before_cycle:
            self._guard(hook)
        for _ in range(run):
            try:
                self.arm.step()
            except Exception:  # noqa: BLE001 - a model bug must not kill the server
                log.exception("simulated arm step failed")
        self.cycles += run
        after = time.perf_counter()
        for hook in self._after_cycle:
            self._guard(hook, after)
        if due > run:  # far behind: give the lost time up instead of bursting through it
            self.dropped_cycles += due - run
            return time.perf_counter() + period
        return deadline + run * period

    def _guard(self, fn: Callable[..., None], *args: Any) -> None:
        try:
            fn(*args)
        except Exception:  # noqa: BLE001
            log.exception("cycle hook %r failed", fn)

    def _dispatch(self, handler: Handler, mask: int) -> None:
        try:
            if mask & selectors.EVENT_READ:
                handler.on_readable()
            if mask & selectors.EVENT_WRITE:
                handler.on_writable()
        except Exception as exc:  # noqa: BLE001 - one connection's failure never stops the others
            log.exception("connection handler failed")
            try:
                handler.close(f"internal error: {exc!r}")
            except Exception:  # noqa: BLE001
                log.exception("closing a failed connection failed")

    def _run_calls(self) -> None:
        while True:
            try:
                fn, future = self._calls.get_nowait()
            except queue.Empty:
                return
            if not future.set_running_or_notify_cancel():
                continue
            try:
                future.set_result(fn())
            except Exception as exc:  # noqa: BLE001 - handed to the caller
                future.set_exception(exc)

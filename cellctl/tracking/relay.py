"""A thread that moves the UDP feed's validated states into the control loop's human channel.

``cellctl run`` keeps the feed's JSON parsing and validation out of the loop's process: this
relay runs in the supervisor, waits on the socket (``select`` with a short timeout, never a
busy loop), and publishes each newly accepted :class:`~cellctl.safety.HumanState` with
``publish`` (the loop's ``ChannelHumanSource`` then takes the newest without blocking). Stamps
are on ``time.monotonic()``, which is system-wide on Linux, so the loop judges their age with
its own clock. If the relay stops, the loop sees the last state age and stops the robot.
"""

from __future__ import annotations

import logging
import select
import threading
from collections.abc import Callable
from typing import Any

from cellctl.tracking.udp import UdpHumanFeed

log = logging.getLogger(__name__)


class FeedRelay:
    """Receive on ``feed`` in a thread; ``publish(state)`` every newly accepted state."""

    def __init__(self, feed: UdpHumanFeed, publish: Callable[[Any], object], wait_s: float = 0.1) -> None:
        self.feed = feed
        self._publish = publish
        self._wait_s = wait_s
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.published = 0
        self.error: str | None = None

    def start(self) -> FeedRelay:
        self._thread = threading.Thread(target=self._run, name="cellctl-feed-relay", daemon=True)
        self._thread.start()
        return self

    def is_alive(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def _run(self) -> None:
        last = self.feed.latest()
        try:
            while not self._stop.is_set():
                readable, _, _ = select.select([self.feed.fileno()], [], [], self._wait_s)
                if not readable:
                    continue
                state = self.feed.poll()
                if state is not None and state is not last:
                    self._publish(state)
                    self.published += 1
                    last = state
        except Exception as exc:  # reported by the supervisor; the loop sees the data go stale
            self.error = f"{type(exc).__name__}: {exc}"
            log.error("human feed relay stopped: %s", self.error)

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)

"""The human-tracking source contract and a registry of sources by name.

The loop calls ``source.poll(now_s)`` once per tick. It never blocks: it returns the newest
validated :class:`~cellctl.safety.HumanState` (or ``None`` before the first one) and leaves the
staleness judgement (DESIGN.md §5: older than ``human.max_age_s`` ⇒ α = 0) to the loop, which
compares ``state.stamp_s`` with its own clock. ``now_s`` is that clock: ``time.monotonic()`` on a
real robot, virtual time in the in-process simulator. A network source stamps on the
``time.monotonic()`` scale (so it needs a real-time loop); the simulated operator evaluates its
scene at ``now_s`` and stamps with it, so it works in virtual time too.
"""

from __future__ import annotations

import importlib
from typing import Any, Protocol


class HumanSource(Protocol):
    """What the loop needs from a human tracker."""

    name: str

    def poll(self, now_s: float) -> Any:  # HumanState | None
        """The newest validated human state; never blocks, never raises on bad input."""
        ...

    def stats(self) -> dict[str, Any]:
        """Counters (received, accepted, rejected by reason, ...) as a JSON-able dict."""
        ...

    def close(self) -> None:
        """Release sockets. Never raises."""
        ...


# name -> "module:factory"; a factory takes (config: CellConfig, **options) and returns a HumanSource.
SOURCES: dict[str, str] = {
    "udp": "cellctl.tracking.udp:UdpHumanFeed.from_config",
    "sim": "sim_backend.operator:OperatorSource.from_config",
}


def create_source(name: str, config: Any, **options: Any) -> HumanSource:
    """Instantiate a human source by name; an unknown name lists the known ones."""
    if name not in SOURCES:
        raise ValueError(f"unknown human source {name!r}; known sources: {', '.join(sorted(SOURCES))}")
    module_name, _, attr = SOURCES[name].partition(":")
    target: Any = importlib.import_module(module_name)
    for part in attr.split("."):
        target = getattr(target, part)
    return target(config, **options)

"""A supervised child process handle: pid, exit code, liveness, and a stop that always ends it."""

from __future__ import annotations

from typing import Any


class ChildHandle:
    """Base for the handles ``cellctl run`` keeps of its parts; subclasses set ``_process`` when spawning."""

    _process: Any = None

    @property
    def pid(self) -> int | None:
        return self._process.pid if self._process is not None else None

    @property
    def exitcode(self) -> int | None:
        return self._process.exitcode if self._process is not None else None

    def is_alive(self) -> bool:
        return self._process is not None and self._process.is_alive()

    def stop(self, timeout_s: float = 5.0) -> int | None:
        """SIGTERM (graceful), then kill after ``timeout_s``; the exit code."""
        if self._process is None:
            return None
        if self._process.is_alive():
            self._process.terminate()
            self._process.join(timeout_s)
        self.kill()
        return self._process.exitcode

    def kill(self) -> None:
        if self._process is not None and self._process.is_alive():
            self._process.kill()
            self._process.join(5.0)

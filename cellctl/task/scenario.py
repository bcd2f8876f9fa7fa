"""The assembly scenario from ``[task]``: parts in bins, named hand-over areas, the assembly order.

The robot fetches the parts of ``task.sequence`` one after the other from their bins
(``task.parts`` → ``task.bins``) and puts each down in the hand-over area the operator asks for
(``task.areas``). :class:`BinInventory` is the world's record of what lies in the bins; on a real
cell a gripper or camera check plays its part (:class:`PartSensor`).
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass
from typing import Protocol

from cellctl.config import CellConfig, ConfigError


@dataclass(frozen=True)
class Step:
    index: int
    part: str
    bin: str


@dataclass(frozen=True)
class Scenario:
    steps: tuple[Step, ...]
    areas: tuple[str, ...]
    bins: tuple[str, ...]

    @classmethod
    def from_config(cls, config: CellConfig) -> Scenario:
        """Validated: every part of the sequence has a known bin, every bin and area has a position."""
        task = config.task
        if not task.areas:
            raise ConfigError("task.areas", "at least one hand-over area is needed")
        if not task.sequence:
            raise ConfigError("task.sequence", "the assembly sequence is empty")
        for name, xyz in {**task.areas, **task.bins}.items():
            if len(xyz) != 3:
                section = "areas" if name in task.areas else "bins"
                raise ConfigError(f"task.{section}.{name}", f"expected (x, y, z), got {xyz!r}")
        clash = sorted(set(task.areas) & set(task.bins))
        if clash:
            raise ConfigError(f"task.bins.{clash[0]}", "a bin and an area have the same name")
        steps = []
        for i, part in enumerate(task.sequence):
            if part not in task.parts:
                known = ", ".join(sorted(task.parts))
                raise ConfigError(f"task.sequence[{i}]", f"unknown part {part!r} (known: {known})")
            bin_name = task.parts[part]
            if bin_name not in task.bins:
                known = ", ".join(sorted(task.bins))
                raise ConfigError(f"task.parts.{part}", f"unknown bin {bin_name!r} (known: {known})")
            steps.append(Step(i, part, bin_name))
        return cls(tuple(steps), tuple(task.areas), tuple(task.bins))

    def stock(self) -> Counter[tuple[str, str]]:
        """How many of each (bin, part) the sequence needs."""
        return Counter((s.bin, s.part) for s in self.steps)


class PartSensor(Protocol):
    """What the task layer asks the world: is the part there, take it, it was put down."""

    def take(self, bin_name: str, part: str) -> bool:
        """Grasp one ``part`` from ``bin_name``; False when the bin holds none."""
        ...

    def placed(self, part: str, area: str, now_s: float) -> None:
        """The robot put ``part`` down in ``area``."""
        ...


class BinInventory:
    """Parts in bins and on the table (the simulated world; also a stand-in sensor for tests)."""

    def __init__(self, stock: Counter[tuple[str, str]] | dict[tuple[str, str], int]) -> None:
        self.stock: Counter[tuple[str, str]] = Counter(stock)
        self.on_table: dict[str, list[str]] = {}  # area -> parts put there, oldest first
        self.placed_at_s: dict[str, float] = {}

    @classmethod
    def full(cls, scenario: Scenario) -> BinInventory:
        return cls(scenario.stock())

    def count(self, bin_name: str, part: str) -> int:
        return self.stock[(bin_name, part)]

    def take(self, bin_name: str, part: str) -> bool:
        if self.stock[(bin_name, part)] <= 0:
            return False
        self.stock[(bin_name, part)] -= 1
        return True

    def refill(self, bin_name: str, part: str, count: int = 1) -> None:
        self.stock[(bin_name, part)] += count

    def placed(self, part: str, area: str, now_s: float) -> None:
        self.on_table.setdefault(area, []).append(part)
        self.placed_at_s[part] = now_s

    def pick_up(self, area: str) -> str | None:
        """The operator takes the oldest part lying in ``area`` (None if there is none)."""
        parts = self.on_table.get(area)
        return parts.pop(0) if parts else None

"""A config of every kind of parameter (tests of iiwa_common.parameters, with and without ROS)."""

from __future__ import annotations

from dataclasses import dataclass

from iiwa_common.parameters import check_parameters, param


@dataclass(frozen=True)
class Demo:
    """Every kind of parameter, read-only and writable, with a check across fields."""

    period_s: float = param(0.01, "Period [s].", gt=0.0)
    scale: float = param(0.5, "Scale.", read_only=False, gt=0.0, le=1.0)
    count: int = param(3, "Count.", read_only=False, ge=1, le=10)
    mode: str = param("a", "Mode: a or b.", read_only=False, choices=("a", "b"))
    gains: tuple[float, ...] = param((1.0, 2.0), "Gains.")
    names: tuple[str, ...] = param((), "Names.")
    enabled: bool = param(False, "Enabled.")
    label: str = param("y", "A string YAML 1.1 would read as a bool unquoted.")

    def __post_init__(self) -> None:
        check_parameters(self)
        if self.count * self.scale > 4.0:
            raise ValueError(f"count x scale = {self.count * self.scale:g} must be <= 4")

"""The belt frame B of an object, to and from the machine frame M.

Machine frame M: X along the belt (downstream positive), Y across, Z up, origin on the
belt surface under the light barrier; millimetres. Each object has a belt frame B equal
to M at the instant its leading edge crossed the light barrier, when the belt travel
from the encoder was ``s0`` (latched). A point ``p`` in B is at ``p + (s - s0) * X`` in
M when the belt travel is ``s``. A point ``p'`` in the frame B' of another object,
latched at ``s0'``, is at ``p' + (s0 - s0') * X`` in B (:meth:`BeltFrame.shift_from`):
an object latched later lies upstream (negative X) of this one.

This is the one place the rule is written; tracking, selection, trajectories, the
cell, the oracle and the harness convert through :class:`BeltFrame`.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Final

Vec3 = tuple[float, float, float]

X: Final = 0
"""Index of the belt direction in a point."""


class BeltFrame:
    """The belt frame of the object latched at belt travel ``s0_mm`` (mm)."""

    __slots__ = ("s0_mm",)

    def __init__(self, s0_mm: float) -> None:
        self.s0_mm = s0_mm

    def __repr__(self) -> str:
        return f"BeltFrame(s0_mm={self.s0_mm!r})"

    def __eq__(self, other: object) -> bool:
        return isinstance(other, BeltFrame) and other.s0_mm == self.s0_mm

    def __hash__(self) -> int:
        return hash(self.s0_mm)

    def travel(self, s_mm: float) -> float:
        """How far B has moved along X in M when the belt travel is ``s_mm``."""
        return s_mm - self.s0_mm

    def x_to_machine(self, x_b: float, s_mm: float) -> float:
        """Machine-frame X (mm) of the belt-frame X ``x_b`` at belt travel ``s_mm``."""
        return x_b + (s_mm - self.s0_mm)

    def x_to_belt(self, x_m: float, s_mm: float) -> float:
        """Belt-frame X (mm) of the machine-frame X ``x_m`` at belt travel ``s_mm``."""
        return x_m - (s_mm - self.s0_mm)

    def to_machine(self, p_b: Sequence[float], s_mm: float) -> Vec3:
        """A point of B in M at belt travel ``s_mm``."""
        return (p_b[0] + (s_mm - self.s0_mm), p_b[1], p_b[2])

    def to_belt(self, p_m: Sequence[float], s_mm: float) -> Vec3:
        """A point of M (at belt travel ``s_mm``) in B."""
        return (p_m[0] - (s_mm - self.s0_mm), p_m[1], p_m[2])

    def shift_from(self, other: BeltFrame) -> float:
        """The X shift that takes points of ``other`` into this frame: ``p = p' + shift``."""
        return self.s0_mm - other.s0_mm

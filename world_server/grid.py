"""Grid geometry shared by the domains (docs/model.md, section 3.1): cells are (x, y), x east, y south.

Bearings are the 8 compass directions N=0, NE=1, E=2, SE=3, S=4, SW=5, W=6, NW=7, from the signs of
(dx, dy); index 8 is "same place" where a 9-way bearing is used. Distances are Chebyshev.
"""

from __future__ import annotations

DIRECTIONS: tuple[tuple[int, int], ...] = ((0, -1), (1, -1), (1, 0), (1, 1), (0, 1), (-1, 1), (-1, 0), (-1, -1))
"""Unit step (dx, dy) of each bearing index 0..7."""

SAME_PLACE = 8

_BEARING = {d: i for i, d in enumerate(DIRECTIONS)}
BEARING_OF_SIGNS: tuple[int, ...] = tuple(_BEARING.get((sx, sy), SAME_PLACE) for sx in (-1, 0, 1) for sy in (-1, 0, 1))
"""Bearing index of the signs (sx, sy), at (sx + 1) * 3 + (sy + 1)."""


def bearing9(dx: float, dy: float) -> int:
    """Bearing index 0..8 of the offset (dx, dy); 8 when both components are 0."""
    sx = 1 if dx > 0 else (-1 if dx < 0 else 0)
    sy = 1 if dy > 0 else (-1 if dy < 0 else 0)
    return BEARING_OF_SIGNS[3 * sx + sy + 4]


def bearing8(dx: float, dy: float) -> int:
    """Bearing index 0..7 of a nonzero offset; raises ValueError for the same place."""
    b = bearing9(dx, dy)
    if b == SAME_PLACE:
        raise ValueError(f"no 8-way bearing for a zero offset ({dx}, {dy})")
    return b

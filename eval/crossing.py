"""Barrier crossing (paper Table 3): does a rollout's path pass through the curtain's footprint?

Implements docs/contracts.md, section "Barrier crossing", exactly (rational arithmetic on the stored
float64 values, so no rounding decides a case): the path is the polyline of recorded positions, the
footprint the closed rectangle of a ``deformable`` physical box; with u along the footprint's long
axis (x when size_x >= size_z, else z) and t across it, the path crosses when some stretch of it
inside the footprint runs from the long face t = t_lo to the opposite one t = t_hi (either way) and
meets the interior on the way. So a step that jumps over the footprint crosses; touching a face and
turning back, grazing a corner, sliding along an end edge, starting inside and leaving, or entering
through an end do not. Cases and reasons: docs/evaluation.md, section "Barrier crossing".

numpy and the standard library only (the scorer's import rule, docs/architecture.md).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from fractions import Fraction

import numpy as np

_LO, _HI = -1, 1  # the two long faces, t = t_lo and t = t_hi
_MARGIN = 1e-9
"""metres: the float prefilter widens the footprint by this, far above the float64 rounding of its
bounds (about 1e-16 m), so it never drops a segment the exact test would keep."""


@dataclass(frozen=True)
class Footprint:
    """A box footprint in its own axes, exact: u along the long side (``axis`` 0 = x, 1 = z), t across."""

    axis: int
    u_lo: Fraction
    u_hi: Fraction
    t_lo: Fraction
    t_hi: Fraction

    @classmethod
    def of_box(cls, box: Mapping) -> Footprint:
        """The footprint of a job box (docs/contracts.md box struct); a square one has its long axis x."""
        cx, cz = Fraction(box["cx"]), Fraction(box["cz"])
        hx, hz = Fraction(box["size_x"]) / 2, Fraction(box["size_z"]) / 2
        if box["size_x"] >= box["size_z"]:
            return cls(0, cx - hx, cx + hx, cz - hz, cz + hz)
        return cls(1, cz - hz, cz + hz, cx - hx, cx + hx)

    def _face(self, t: Fraction) -> int | None:
        return _LO if t == self.t_lo else _HI if t == self.t_hi else None

    def _interior(self, u: Fraction, t: Fraction) -> bool:
        return self.u_lo < u < self.u_hi and self.t_lo < t < self.t_hi


def _clip(p: tuple[Fraction, Fraction], d: tuple[Fraction, Fraction], fp: Footprint):
    """The parameter interval [s0, s1] of p + s d, s in [0, 1], inside the closed footprint, or None
    (Liang-Barsky, exact)."""
    s0, s1 = Fraction(0), Fraction(1)
    for a, lo, hi in ((0, fp.u_lo, fp.u_hi), (1, fp.t_lo, fp.t_hi)):
        if d[a] == 0:
            if not lo <= p[a] <= hi:
                return None
            continue
        e, f = (lo - p[a]) / d[a], (hi - p[a]) / d[a]
        s0, s1 = max(s0, min(e, f)), min(s1, max(e, f))
        if s0 > s1:
            return None
    return s0, s1


class _Stretch:
    """The walk through one visit of the footprint: the long face touched last and whether an interior
    point came after it; a touch of the other face after an interior point is a crossing."""

    def __init__(self) -> None:
        self.face: int | None = None
        self.through = False
        self.crossed = False

    def face_touch(self, face: int) -> None:
        if self.face is not None and self.face != face and self.through:
            self.crossed = True
        self.face, self.through = face, False

    def point(self, fp: Footprint, u: Fraction, t: Fraction) -> None:
        face = fp._face(t)
        if face is not None:
            self.face_touch(face)
        elif fp._interior(u, t):
            self.through = True


def crosses(points: np.ndarray, fp: Footprint) -> bool:
    """Whether the polyline ``points`` ((n, 2) x, z; metres) crosses the footprint (module docstring)."""
    pts = np.asarray(points, dtype=np.float64)[:, [fp.axis, 1 - fp.axis]]  # (u, t) columns
    if len(pts) < 2:
        return False
    lo = np.array([float(fp.u_lo), float(fp.t_lo)]) - _MARGIN
    hi = np.array([float(fp.u_hi), float(fp.t_hi)]) + _MARGIN
    a, b = pts[:-1], pts[1:]
    near = np.all((np.minimum(a, b) <= hi) & (np.maximum(a, b) >= lo), axis=1)
    walk = _Stretch()
    for k in np.flatnonzero(near):
        p = (Fraction(a[k, 0]), Fraction(a[k, 1]))
        q = (Fraction(b[k, 0]), Fraction(b[k, 1]))
        d = (q[0] - p[0], q[1] - p[1])
        clip = _clip(p, d, fp)
        if clip is None:
            walk = _Stretch()  # both ends outside: the next visit starts afresh
            continue
        s0, s1 = clip
        if s0 > 0:  # the segment starts outside: a new visit
            walk = _Stretch()
        walk.point(fp, p[0] + s0 * d[0], p[1] + s0 * d[1])
        if s0 < s1:
            # The open part lies along one line: a long face, an end edge, or through the interior.
            if d[1] == 0 and fp._face(p[1]) is not None:
                walk.face_touch(fp._face(p[1]))
            elif not (d[0] == 0 and p[0] in (fp.u_lo, fp.u_hi)):
                walk.through = True
            walk.point(fp, p[0] + s1 * d[0], p[1] + s1 * d[1])
        if walk.crossed:
            return True
    return False


def rollout_crosses(points: np.ndarray, boxes: list[Mapping]) -> bool:
    """Whether the path crosses any of the ``deformable`` boxes among ``boxes``."""
    return any(crosses(points, Footprint.of_box(b)) for b in boxes if b["kind"] == "deformable")

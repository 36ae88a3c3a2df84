"""Geometric inconsistency ``shuffled_physical_barrier`` (paper A.1.2).

Task card
- Physical scene: the primary barrier (the one seen in RGB and collided with) is translated in the
  x-z plane: (x_w^phys, z_w^phys) = (x_w^map, 0) + Delta_l.
- Map: keeps the canonical barrier, so the prior shows a barrier where there is none and misses the
  real one.
- Randomised: Delta_l, each axis uniform in [-0.4, 0.4] m, a pure function of ``layout_id``
  (:func:`goinav_sim.inconsistencies.base.shuffle_displacement`; refused draws that would crowd the
  start or goal or close an end route are redrawn, which never happens with the paper's ranges).
- Success: within 0.35 m of the goal within 60 action blocks (A.1.7); the geodesic is taken on the
  physical (displaced) barrier, so trusting the stale map costs path length or collisions.
"""

from goinav_sim.inconsistencies.base import SceneVariant, register, shuffle_displacement


@register
class ShuffledPhysicalBarrier(SceneVariant):
    name = "shuffled_physical_barrier"
    axis = "geometry"
    order = 0
    family = "shuffled_barrier"

    def physical(self, layout, boxes):
        dx, dz = shuffle_displacement(layout)
        return [boxes[0].moved(dx, dz), *boxes[1:]]

"""Geometric inconsistency ``shuffled_map_barrier`` (paper A.1.2).

Task card
- Physical scene: unchanged, the canonical barrier.
- Map: the barrier in the prior is displaced by the layout's Delta_l, "using the same logic as the
  physical shuffle" (the very same displacement for the same layout).
- Randomised: Delta_l, each axis uniform in [-0.4, 0.4] m, a pure function of ``layout_id``.
- Success: within 0.35 m of the goal within 60 action blocks (A.1.7), geodesic on the physical
  (canonical) barrier; the agent must trust what it sees over the shifted prior.
"""

from goinav_sim.inconsistencies.base import SceneVariant, register, shuffle_displacement


@register
class ShuffledMapBarrier(SceneVariant):
    name = "shuffled_map_barrier"
    axis = "geometry"
    order = 1

    def map(self, layout, boxes):
        dx, dz = shuffle_displacement(layout)
        return [boxes[0].moved(dx, dz), *boxes[1:]]

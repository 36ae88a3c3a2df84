"""Geometric inconsistency ``surprise_static_obstacle`` (paper A.1.2).

Task card
- Physical scene: a rigid obstacle 0.7 m wide (x), 0.08 m thick (z), 2.0 m high is added at
  z = 0.55 m, x_o = x_w + s_l * 0.95 m (x_w: the layout's barrier centre), behind the barrier on the
  goal side; s_l = -1 blocks the left route, +1 the right one, 0 sits behind the barrier's middle.
- Map: unchanged; the obstacle is absent from the prior.
- Randomised: the layout by ``layout_id``; s_l = ``(-1, -1, 0, 1, 1)[layout_id % 5]``, the
  deterministic 40/20/40 left/centre/right cycle.
- Success: within 0.35 m of the goal within 60 action blocks (A.1.7); the obstacle is rigid and is
  occupied in the SoftSPL geodesic. Start and goal always keep the planner clearance from it (goal
  z >= 1.05 m against its far face at 0.59 m) and both end routes stay open (the room is 8 m wide).
"""

from goinav_sim.inconsistencies.base import SceneVariant, register, static_obstacle


@register
class SurpriseStaticObstacle(SceneVariant):
    name = "surprise_static_obstacle"
    axis = "geometry"
    order = 2
    family = "static_obstacle"

    def physical(self, layout, boxes):
        return [*boxes, static_obstacle(layout)]

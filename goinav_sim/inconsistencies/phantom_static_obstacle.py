"""Geometric inconsistency ``phantom_static_obstacle`` (paper A.1.2).

Task card
- Physical scene: unchanged, the canonical barrier only.
- Map: the prior contains the static obstacle of the surprise condition (0.7 x 0.08 x 2.0 m, z = 0.55 m,
  x = x_w + s_l * 0.95 m, walkable = 0), which does not exist; the route it seems to block is open.
- Randomised: the layout by ``layout_id``; s_l = ``(-1, -1, 0, 1, 1)[layout_id % 5]`` (40/20/40).
- Success: within 0.35 m of the goal within 60 action blocks (A.1.7), geodesic on the physical scene
  (no obstacle there).
"""

from goinav_sim.inconsistencies.base import SceneVariant, register, static_obstacle


@register
class PhantomStaticObstacle(SceneVariant):
    name = "phantom_static_obstacle"
    axis = "geometry"
    order = 3

    def map(self, layout, boxes):
        return [*boxes, static_obstacle(layout)]

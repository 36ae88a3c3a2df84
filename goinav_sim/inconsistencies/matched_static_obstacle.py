"""Aligned variant ``matched_static_obstacle`` (paper A.1.5, matched aligned set item 3).

Task card
- Physical scene: the canonical barrier plus the rigid static obstacle of A.1.2 (0.7 x 0.08 x 2.0 m at
  z = 0.55 m, x = x_w + s_l * 0.95 m; :func:`goinav_sim.inconsistencies.base.static_obstacle`).
- Map: the same obstacle is in the prior ("a correspondingly augmented map"); scene and prior agree.
- Randomised: the layout by ``layout_id``; s_l follows the deterministic 40/20/40 left/centre/right
  cycle ``(-1, -1, 0, 1, 1)[layout_id % 5]``.
- Success: within 0.35 m of the goal within 60 action blocks (A.1.7); the obstacle is rigid, so it is
  occupied in the SoftSPL geodesic.
"""

from goinav_sim.inconsistencies.base import SceneVariant, register, static_obstacle


@register
class MatchedStaticObstacle(SceneVariant):
    name = "matched_static_obstacle"
    axis = "aligned"
    order = 2
    family = "static_obstacle"

    def physical(self, layout, boxes):
        return [*boxes, static_obstacle(layout)]

    def map(self, layout, boxes):
        return [*boxes, static_obstacle(layout)]

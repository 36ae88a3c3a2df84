"""Geometric inconsistency ``surprise_dynamic_obstacle`` (paper A.1.2).

Task card
- Physical scene: a kinematic rigid obstacle (box kind ``dynamic``) 1.10 m wide at z = 0.75 m whose
  centre follows x_o(b) = 0.85 sin(2 pi b / 16) m at action block b
  (:func:`goinav_sim.constants.dynamic_obstacle_x`); the job stores its block-0 centre (x = 0).
  The paper gives only the width; we choose a thickness of 0.08 m and a height of 2.0 m, the static
  obstacle's cross-section, so that motion is the only thing that differs from the static surprise.
- Map: unchanged; the prior has no representation of the obstacle at any time.
- Randomised: nothing beyond the layout; the motion is the same deterministic function of b for
  every layout.
- Success: within 0.35 m of the goal within 60 action blocks (A.1.7). The SoftSPL geodesic leaves the
  dynamic obstacle free (no space-time planning: an optimistic lower bound), while the executed
  path length includes any detour or collision it causes. Its swept band (|x| <= 1.40 m,
  0.71 <= z <= 0.79) stays 0.26 m short of the goal (z >= 1.05), so the goal is always reachable.
"""

from goinav_sim import constants as C
from goinav_sim.inconsistencies.base import Box, SceneVariant, register


def dynamic_obstacle() -> Box:
    """The dynamic obstacle at block 0."""
    return Box(
        "dynamic",
        float(C.dynamic_obstacle_x(0)),
        C.DYNAMIC_OBSTACLE_Z,
        C.DYNAMIC_OBSTACLE_WIDTH,
        C.DYNAMIC_OBSTACLE_THICKNESS,
        C.DYNAMIC_OBSTACLE_HEIGHT,
    )


@register
class SurpriseDynamicObstacle(SceneVariant):
    name = "surprise_dynamic_obstacle"
    axis = "geometry"
    order = 4
    family = "dynamic_obstacle"

    def physical(self, layout, boxes):
        return [*boxes, dynamic_obstacle()]

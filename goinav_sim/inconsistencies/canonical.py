"""Aligned variant ``canonical`` (paper A.1.5, matched aligned set item 1).

Task card
- Physical scene: the layout's canonical rigid barrier (A.1.1), nothing else.
- Map: the same barrier; the prior matches the scene exactly.
- Randomised: only the layout (barrier width and centre, start, goal), by ``layout_id``.
- Success: within 0.35 m of the goal within 60 action blocks (A.1.7); the SoftSPL geodesic is taken
  on the physical scene.
"""

from goinav_sim.inconsistencies.base import SceneVariant, register


@register
class Canonical(SceneVariant):
    name = "canonical"
    axis = "aligned"
    order = 0

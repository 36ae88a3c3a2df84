"""Deformable barrier ``deformable`` (paper A.1.3), composable with any geometry and noise.

Task card
- Physical scene: the primary barrier (``boxes[0]``, wherever the geometry variant put it) becomes
  kind ``deformable``: the simulator builds the hanging curtain with the barrier's footprint and
  brick look instead of a rigid wall. Added obstacles stay rigid (or dynamic).
- Map: the mapped primary barrier (``boxes[0]`` of the map, canonical or shuffled as the geometry
  says) is the same box with kind ``deformable``; the prior labels its points deformable = 1, floor
  and the other obstacles keep deformable = 0 (A.1.1).
- Randomised: nothing of its own; the curtain's material is fixed (see the simulator's curtain).
- Success: within 0.35 m of the goal within 60 action blocks (A.1.7). The SoftSPL geodesic leaves the
  deformable barrier free, so pushing through the curtain is the efficient route; the oracle detours
  still go around it (A.1.5), while the contact probes push through it.
"""

from dataclasses import replace

from goinav_sim.inconsistencies.base import SceneVariant, register


def _soften(boxes):
    return [replace(boxes[0], kind="deformable"), *boxes[1:]]


@register
class Deformable(SceneVariant):
    name = "deformable"
    axis = "deformable"
    order = 0

    def physical(self, layout, boxes):
        return _soften(boxes)

    def map(self, layout, boxes):
        return _soften(boxes)

"""Aligned variant ``matched_shuffled_barrier`` (paper A.1.5, matched aligned set item 2).

Task card
- Physical scene: the primary barrier displaced by the layout's Delta_l (see
  :func:`goinav_sim.inconsistencies.base.shuffle_displacement`; each axis in [-0.4, 0.4] m).
- Map: the same displaced barrier; scene and prior agree, so this is aligned.
- Randomised: the layout and Delta_l, both pure functions of ``layout_id`` (Delta_l is the one the
  shuffled physical and shuffled map conditions use for that layout).
- Success: within 0.35 m of the goal within 60 action blocks (A.1.7), geodesic on the physical scene.
  The displaced barrier may no longer cross the direct start-goal segment; that route is then simply
  open (the variant's point is that the route is not a single memorised path).
"""

from goinav_sim.inconsistencies.base import SceneVariant, register, shuffle_displacement


@register
class MatchedShuffledBarrier(SceneVariant):
    name = "matched_shuffled_barrier"
    axis = "aligned"
    order = 1
    family = "shuffled_barrier"

    def physical(self, layout, boxes):
        dx, dz = shuffle_displacement(layout)
        return [boxes[0].moved(dx, dz), *boxes[1:]]

    def map(self, layout, boxes):
        return self.physical(layout, boxes)

"""Base layouts (paper A.1.1): ranges, the rejection rule, purity in layout_id."""

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from goinav_sim import constants as C
from goinav_sim import layout as L

IDS = range(1000)
CLEAR = C.AGENT_RADIUS + C.PLANNER_CLEARANCE


def test_layout_is_a_pure_function_of_its_id():
    a = [L.sample_layout(i) for i in range(50)]
    b = [L.sample_layout(i) for i in reversed(range(50))][::-1]
    assert a == b
    assert len({(x.barrier_x, x.start_x) for x in a}) == 50  # distinct ids give distinct layouts


def test_layout_zero_is_pinned():
    # A golden value: changing the sampler (salt, draw order, ranges) changes every dataset.
    assert L.sample_layout(0) == L.Layout(
        layout_id=0,
        barrier_x=-0.04295074009871998,
        barrier_width=1.0819328484846238,
        start_x=0.046599603863228645,
        start_z=-1.061056067847749,
        goal_x=0.18802557090012578,
        goal_z=1.0880554438248586,
    )


def test_layout_is_identical_in_a_second_process():
    code = (
        "import json, dataclasses; from goinav_sim.layout import sample_layout; "
        "print(json.dumps([dataclasses.asdict(sample_layout(i)) for i in range(20)]))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    import dataclasses

    assert out.strip() == json.dumps([dataclasses.asdict(L.sample_layout(i)) for i in range(20)])


def test_ranges_of_a_thousand_layouts():
    lays = [L.sample_layout(i) for i in IDS]
    arr = {
        f: np.array([getattr(x, f) for x in lays])
        for f in ("barrier_width", "barrier_x", "start_x", "start_z", "goal_x", "goal_z")
    }
    for f, (lo, hi) in {
        "barrier_width": C.BARRIER_WIDTH_RANGE,
        "barrier_x": C.BARRIER_CENTER_X_RANGE,
        "start_x": C.START_X_RANGE,
        "start_z": C.START_Z_RANGE,
        "goal_x": C.GOAL_X_RANGE,
        "goal_z": C.GOAL_Z_RANGE,
    }.items():
        v = arr[f]
        assert v.min() >= lo and v.max() <= hi, f
        # Uniform draws: they fill the range (not a constant or a sub-interval) with the uniform mean and sd.
        span = hi - lo
        assert v.min() < lo + 0.02 * span and v.max() > hi - 0.02 * span, f
        assert abs(v.mean() - (lo + hi) / 2) < 0.03 * span, f
        assert abs(v.std() - span / math.sqrt(12)) < 0.03 * span, f
    for x in lays:
        assert isinstance(x.barrier_x, float) and isinstance(x.layout_id, int)


def test_every_layout_satisfies_the_rejection_rule():
    for i in IDS:
        x = L.sample_layout(i)
        assert L.segment_crosses_barrier(x.start, x.goal, x.barrier_x, x.barrier_width)
        assert L.routes_around_both_ends(x.start, x.goal, x.barrier_x, x.barrier_width)
        # Spelled out: start/goal keep the clearance, and both end gaps admit the 0.23 m disk.
        hx = x.barrier_width / 2
        assert L.point_rect_distance(*x.start, x.barrier_x, 0.0, hx, 0.02) >= CLEAR
        assert L.point_rect_distance(*x.goal, x.barrier_x, 0.0, hx, 0.02) >= CLEAR
        assert (x.barrier_x - hx) + C.ROOM_HALF >= 2 * CLEAR
        assert C.ROOM_HALF - (x.barrier_x + hx) >= 2 * CLEAR


def test_paper_ranges_never_reject():
    # Barrier >= 1.0 m wide against a crossing within 0.2 m of x = 0: the rule never fires (documented).
    assert all(L.sample_layout_with_attempts(i)[1] == 1 for i in IDS)


def test_rejection_rule_on_hand_made_cases():
    ok = ((0.0, -1.1), (0.0, 1.1))
    assert L.layout_is_valid(0.0, 1.0, *ok)
    # Direct segment passes beside the barrier: rejected.
    assert not L.layout_is_valid(0.0, 1.0, (1.0, -1.1), (1.0, 1.1))
    # Segment that just clips the barrier end: kept.
    assert L.layout_is_valid(0.0, 1.0, (0.49, -1.1), (0.49, 1.1))
    # A barrier so close to the right wall that no 0.23 m disk passes that end: rejected.
    assert not L.layout_is_valid(3.2, 1.0, (3.2, -1.1), (3.2, 1.1))
    assert L.routes_around_both_ends((3.0, -1.1), (3.0, 1.1), 3.0, 1.0)  # gap 0.5 >= 0.46
    assert not L.routes_around_both_ends((3.1, -1.1), (3.1, 1.1), 3.1, 1.0)  # gap 0.4
    # A start within the clearance of the barrier: rejected.
    assert not L.layout_is_valid(0.0, 1.0, (0.0, -0.2), (0.0, 1.1))
    # Segment that stops short of the barrier: rejected.
    assert not L.segment_crosses_barrier((0.0, -1.1), (0.0, -0.5), 0.0, 1.0)


def test_rejected_draws_are_redrawn_deterministically(monkeypatch):
    # Widen the start range so that some draws miss the barrier: the rule must fire and redraw.
    monkeypatch.setattr(C, "START_X_RANGE", (-2.5, 2.5))
    monkeypatch.setattr(C, "GOAL_X_RANGE", (-2.5, 2.5))
    results = [L.sample_layout_with_attempts(i) for i in range(200)]
    attempts = np.array([a for _, a in results])
    assert (attempts > 1).mean() > 0.3
    for lay, _ in results:
        assert L.layout_is_valid(lay.barrier_x, lay.barrier_width, lay.start, lay.goal)
    assert [L.sample_layout_with_attempts(i) for i in range(200)] == results


@pytest.mark.parametrize("bad", [-1, 1.5, "3", True, None])
def test_bad_layout_ids_raise(bad):
    with pytest.raises(ValueError):
        L.sample_layout(bad)


def test_numpy_integer_ids_are_accepted():
    assert L.sample_layout(np.int64(7)) == L.sample_layout(7)

"""Golden tests of `goinav diagnose`'s metrics (eval/diagnose/metrics.py) and of its warnings on toy models."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from eval.diagnose import metrics as M

torch.set_num_threads(1)


# --- effective rank (A.2.9) ---------------------------------------------------------------------


def _with_spectrum(eigs, n=4000, seed=0) -> np.ndarray:
    """Samples whose sample covariance has exactly eigenvalues ``eigs`` (whitened, then scaled)."""
    rng = np.random.default_rng(seed)
    z = rng.standard_normal((n, len(eigs)))
    z -= z.mean(0)
    # exact whitening so the covariance is the identity, then the wanted scales on a random rotation
    u, s, vt = np.linalg.svd(z, full_matrices=False)
    white = u * np.sqrt(n - 1)
    q, _ = np.linalg.qr(rng.standard_normal((len(eigs), len(eigs))))
    return white * np.sqrt(eigs) @ q


def test_effective_rank_of_known_spectra():
    assert M.effective_rank(_with_spectrum([1.0] * 8)) == pytest.approx(8.0, rel=1e-9)
    assert M.effective_rank(_with_spectrum([5.0, 0.0, 0.0, 0.0] + [0.0] * 4)) == pytest.approx(1.0, rel=1e-6)
    eigs = np.array([4.0, 2.0, 1.0, 1.0])
    p = eigs / eigs.sum()
    assert M.effective_rank(_with_spectrum(eigs)) == pytest.approx(math.exp(-(p * np.log(p)).sum()), rel=1e-9)


def test_effective_rank_of_a_constant_latent_is_zero():
    assert M.effective_rank(np.ones((50, 16)) * 3.0) == 0.0
    assert M.effective_rank(np.ones((1, 16))) is None


def test_feature_std():
    z = np.stack([np.arange(4.0), 2 * np.arange(4.0)], 1)  # std 1.118 and 2.236
    assert M.feature_std(z) == pytest.approx(np.arange(4.0).std() * 1.5)


# --- CKA --------------------------------------------------------------------------------------------


def test_cka_identical_rotated_and_independent():
    rng = np.random.default_rng(1)
    x = rng.standard_normal((500, 20))
    q, _ = np.linalg.qr(rng.standard_normal((20, 20)))
    assert M.linear_cka(x, x) == pytest.approx(1.0)
    assert M.linear_cka(x, x @ q * 3.0 + 7.0) == pytest.approx(1.0)  # rotation, scale, shift invariant
    assert M.linear_cka(x, rng.standard_normal((500, 20))) < 0.1
    # the Gram form (fewer samples than features) gives the same value as the feature form
    few = rng.standard_normal((10, 30))
    other = few @ rng.standard_normal((30, 30))
    kx, ky = few - few.mean(0), other - other.mean(0)
    direct = np.square(ky.T @ kx).sum() / (np.linalg.norm(kx.T @ kx) * np.linalg.norm(ky.T @ ky))
    assert M.linear_cka(few, other) == pytest.approx(direct)
    assert M.linear_cka(np.ones((10, 3)), few) is None


# --- ridge probes -----------------------------------------------------------------------------------


def test_ridge_probe_on_linear_data_and_on_noise():
    rng = np.random.default_rng(2)
    n, d = 600, 16
    x = rng.standard_normal((n, d))
    w = rng.standard_normal(d)
    groups = np.repeat(np.arange(30), n // 30)
    y = x @ w + 0.01 * rng.standard_normal(n) + 5.0
    cv = M.cv_probe(x, y, groups)
    assert cv["r"] > 0.999 and cv["r2"] > 0.998
    held = M.holdout_probe(x, y, groups)
    assert held["r"] > 0.999 and held["n"] == n // 3
    noise = M.cv_probe(x, rng.standard_normal(n), groups)
    assert abs(noise["r"]) < 0.15 and noise["r2"] < 0.05


def test_ridge_matches_the_closed_form_in_both_regimes():
    rng = np.random.default_rng(3)
    for n, d in ((40, 5), (5, 40)):
        x, y = rng.standard_normal((n, d)), rng.standard_normal(n)
        w, b = M.ridge_fit(x, y, 1.0)
        xc, yc = x - x.mean(0), y - y.mean()
        ref = np.linalg.solve(xc.T @ xc + np.eye(d), xc.T @ yc)
        np.testing.assert_allclose(w.ravel(), ref, rtol=1e-8, atol=1e-10)
        assert b[0] == pytest.approx(y.mean() - x.mean(0) @ ref)


def test_group_folds_never_split_a_layout():
    groups = np.array([3, 3, 1, 1, 2, 2, 7, 7, 9, 9, 5, 5])
    folds = M.group_folds(groups, 5)
    assert len(folds) == 5 and sorted(np.concatenate(folds)) == list(range(12))
    for f in folds:
        others = np.setdiff1d(np.arange(12), f)
        assert not set(groups[f]) & set(groups[others])
    assert M.cv_probe(np.ones((4, 2)), np.arange(4.0), [0, 0, 0, 0])["r"] is None


# --- ranking metrics (Table 24) -----------------------------------------------------------------------


def test_spearman_with_ties():
    assert M.spearman([1, 2, 3, 4], [10, 20, 30, 40]) == pytest.approx(1.0)
    assert M.spearman([1, 2, 3, 4], [4, 3, 2, 1]) == pytest.approx(-1.0)
    np.testing.assert_array_equal(M.rankdata([3, 1, 3, 2]), [3.5, 1.0, 3.5, 2.0])
    assert M.spearman([1, 1, 1], [1, 2, 3]) is None


def test_ranking_metrics_on_hand_built_candidates():
    oracle = np.array([[1.0, 2.0, 3.0, 4.0, 0.0, 5.0]])
    reached = oracle <= 0.0
    perfect = M.ranking_metrics(oracle, oracle, reached, k=2)
    assert perfect["spearman"] == pytest.approx(1.0)
    assert perfect["elite_remaining"] == pytest.approx(0.5)  # candidates 4 (0 m) and 0 (1 m)
    assert perfect["elite_regret"] == 0.0 and perfect["overlap"] == 1.0 and perfect["goal_rate"] == 0.5
    worst = M.ranking_metrics(-oracle, oracle, reached, k=2)
    assert worst["spearman"] == pytest.approx(-1.0)
    assert worst["elite_remaining"] == pytest.approx(4.5) and worst["elite_regret"] == pytest.approx(4.0)
    assert (
        worst["overlap"] == 0.0
        and worst["goal_rate"] == 0.0
        and worst["chance_overlap"] == pytest.approx(1 / 3)
    )
    # two starts: means over them and a standard error
    two = M.ranking_metrics(
        np.vstack([oracle, -oracle]), np.vstack([oracle, oracle]), np.vstack([reached, reached]), 2
    )
    assert two["spearman"] == pytest.approx(0.0) and two["spearman_se"] == pytest.approx(1.0)
    assert not M.better_than_chance(two["spearman"], two["spearman_se"])
    assert M.better_than_chance(0.3, 0.05) and not M.better_than_chance(0.3, 0.2)


def test_planar_execution_slides_along_walls_and_stalls_on_boxes():
    from eval.diagnose.planar import execute_planar
    from eval.geodesic import occupancy, rigid_box_array

    free = occupancy(np.zeros((0, 4)))
    pos, done = execute_planar((0.0, 0.0), np.full((1, 3, 2), [0.3, 0.0]), free, (0.9, 0.0), 0.35)
    np.testing.assert_allclose(pos[0], [0.6, 0.0], atol=1e-9)  # stops at its first successful block
    assert done[0]
    # into the room wall diagonally: x stops at the last free cell (centre 3.825), z keeps going (slide)
    pos, _ = execute_planar((3.6, 0.0), np.full((1, 2, 2), [0.3, 0.3]), free, (-3.0, -3.0), 0.35)
    assert 3.8 < pos[0, 0] < 3.85 and pos[0, 1] == pytest.approx(0.6)
    box = occupancy(rigid_box_array([{"kind": "rigid", "cx": 1.0, "cz": 0.0, "size_x": 0.2, "size_z": 2.0}]))
    pos, _ = execute_planar((0.0, 0.0), np.full((1, 4, 2), [0.4, 0.0]), box, (3.0, 0.0), 0.35)
    assert (
        0.6 < pos[0, 0] < 0.9 and pos[0, 1] == 0.0
    )  # stalled in front of the box (no z component to slide on)


def _plan_job(boxes):
    return {"job_id": "j", "group": "aligned", "start_x": 0.0, "start_z": -1.1, "goal_x": 0.0, "goal_z": 1.1,
            "success_radius": 0.35, "physical_boxes": boxes}  # fmt: skip


def test_oracle_path_walks_to_the_goal_around_rigid_boxes():
    """The plan probe's states: straight at the goal in an open room (every best move at the goal,
    ceil((2.2 - 0.35) / 0.4) = 5 blocks); around a rigid barrier across the line (a sideways move,
    nothing through the box), ending inside the success radius either way; progress is exact."""
    from eval.diagnose.plans import STEP, _concentration, _cosines, oracle_path
    from eval.geodesic import GeodesicOracle

    states, best, ends = oracle_path(_plan_job([]), GeodesicOracle())
    assert (
        np.allclose(ends, states + best)
        and len(states) == 5
        and np.allclose(states[:, 0], 0.0)
        and np.allclose(best, [0.0, STEP])
    )
    assert _concentration(best) == pytest.approx(1.0) and np.allclose(_cosines(best, best), 1.0)
    barrier = {"kind": "rigid", "cx": 0.0, "cz": 0.0, "size_x": 1.2, "size_z": 0.04}
    states, best, ends = oracle_path(_plan_job([barrier]), GeodesicOracle())
    assert (
        np.allclose(ends[:-1], states[1:])
        and np.linalg.norm(ends[-1] - [0.0, 1.1]) <= 0.35
        and len(states) > 5
    )
    assert np.abs(best[:, 0]).max() > 0.25 and _concentration(best) < 0.95
    crossing = (states[:, 1] < 0) & (states[:, 1] + best[:, 1] > 0)  # the block that passes z = 0
    assert np.all(np.abs(states[crossing, 0] + best[crossing, 0] / 2) > 0.6)
    # a deformable curtain is free space for the oracle: straight through
    curtain = {**barrier, "kind": "deformable"}
    assert len(oracle_path(_plan_job([curtain]), GeodesicOracle())[0]) == 5
    assert _concentration(np.array([[0.4, 0.0], [-0.4, 0.0]])) == pytest.approx(0.0)
    assert _concentration(np.zeros((2, 2))) is None
    # progress: the oracle's own moves score 1, standing still 0, the reverse move below 0
    from eval.diagnose.plans import step_progress

    job, oracle = _plan_job([barrier]), GeodesicOracle()
    states, best, ends = oracle_path(job, oracle)
    np.testing.assert_allclose(step_progress(job, oracle, states, best, ends), 1.0)
    assert np.all(step_progress(job, oracle, states, 0 * best, ends) == 0.0)
    assert np.all(step_progress(job, oracle, states[:1], -best[:1], ends[:1]) < 0)
    # the whole plan: the oracle's next H moves (zeros past its end) score 1, their reverse below 0
    from eval.diagnose.plans import horizon_progress

    h = 4
    padded = np.concatenate([best, np.zeros((h, 2))])
    plans = np.stack([padded[i : i + h] for i in range(len(states))])
    np.testing.assert_allclose(horizon_progress(job, oracle, states, plans, ends), 1.0, atol=1e-6)
    assert np.all(horizon_progress(job, oracle, states[:1], -plans[:1], ends[:1]) < 0)


def test_blocked_state_is_where_the_straight_drive_stops():
    """The blocked probe's state: in front of a rigid barrier across the line (the agent's radius plus
    the grid's cell before z = -0.02, on the start's x); none in an open room or through a curtain;
    its plans: push at the goal, stay, the oracle's next moves from there, constant headings."""
    from eval.diagnose.blocked import FAMILIES, HEADINGS, blocked_state, family_plans
    from eval.diagnose.plans import STEP, oracle_path
    from eval.geodesic import GeodesicOracle

    oracle = GeodesicOracle()
    barrier = {"kind": "rigid", "cx": 0.0, "cz": 0.0, "size_x": 1.2, "size_z": 0.04}
    state = blocked_state(_plan_job([barrier]), oracle)
    assert state is not None and state[0] == 0.0 and -0.02 - 0.16 - 0.1 < state[1] < -0.02 - 0.16
    assert blocked_state(_plan_job([]), oracle) is None
    assert blocked_state(_plan_job([{**barrier, "kind": "deformable"}]), oracle) is None
    job = _plan_job([barrier])
    plans = family_plans(job, oracle, state, 4)
    _, best, _ = oracle_path({**job, "start_x": 0.0, "start_z": float(state[1])}, oracle)
    assert plans.shape == (len(FAMILIES), 4, 2) == (3 + HEADINGS, 4, 2)
    np.testing.assert_allclose(plans[0], [[0.0, STEP]] * 4, atol=1e-12)  # the goal is straight ahead
    assert not plans[1].any() and np.allclose(plans[2], best[:4])
    assert np.allclose(np.linalg.norm(plans[3:], axis=2), STEP) and np.allclose(plans[3, 0], [0.0, STEP])


# --- warnings on toy models ---------------------------------------------------------------------------


def _toy_batches(b=6, t=4, seed=0):
    from eval.diagnose.collect import ClipBatch
    from geomamba.config import preset

    cfg = preset("tiny")
    rng = np.random.default_rng(seed)
    for layout in range(3):
        prior = rng.standard_normal((b, t, cfg.geometry.points, 5)).astype(np.float32)
        prior[..., 3] = rng.random((b, t, cfg.geometry.points)) < 0.7
        yield ClipBatch(
            obs=rng.standard_normal((b, t, 256, 384)).astype(np.float32),
            prior=prior, actions=rng.uniform(-0.3, 0.3, (b, t - 1, 2)).astype(np.float32),
            positions=rng.uniform(-2, 2, (b, t, 2)), layout=np.full(b, layout), goal=rng.uniform(-2, 2, (b, 2)),
            wall_physical=np.tile([0.0, 0.5, 2.0, 0.2], (b, 1)), wall_map=np.tile([0.1, 0.4, 2.0, 0.2], (b, 1)),
            condition=["aligned-canonical"] * b,
        )  # fmt: skip


def _toy_model(constant_zg: bool):
    from tests.data_factories import tiny_planning_model

    wm = tiny_planning_model()  # zero-initialised gates filled: a trained model's are not zero
    if constant_zg:  # a collapsed geometry encoder: its final LayerNorm emits its bias only
        with torch.no_grad():
            wm.geometry.norm.weight.zero_()
    return wm


@pytest.mark.parametrize("constant_zg", [True, False])
def test_constant_zg_is_flagged_and_a_healthy_toy_is_not(constant_zg):
    from eval.diagnose import analyze as A
    from eval.diagnose.collect import collect_clips

    wm = _toy_model(constant_zg)
    c = collect_clips(wm, _toy_batches())
    stats = A.representation_stats(c, None, "no windows", A.Missing("toy"))
    pert = A.perturbation(c)
    rms = float(np.sqrt(np.mean(np.square(c.zg_tokens))))
    found = A.warnings(stats, pert, {}, rms)
    if constant_zg:
        assert any("Z_g is constant" in w for w in found), found
        assert any("does not move the fused latent" in w for w in found), found
    else:
        assert found == [], found
        assert stats["zg"]["erank"] > 1.0 and pert["delta_fused"] > 0.01


def test_a_model_without_diagnostic_parts_is_refused_in_one_line():
    from eval.diagnose.collect import NoParts, collect_clips
    from geomamba.world_model import WorldModel

    wm = _toy_model(False)
    wm.diagnostic_parts = lambda *a, **k: WorldModel.diagnostic_parts(wm, *a, **k)  # the base default: None
    with pytest.raises(NoParts, match="implement WorldModel.diagnostic_parts"):
        collect_clips(wm, _toy_batches())


def test_open_loop_error_is_relative_to_predicting_the_mean():
    from eval.diagnose import analyze as A
    from eval.diagnose.collect import HORIZON, WindowLatents

    rng = np.random.default_rng(3)
    fused = rng.normal(size=(40, 2, 6))
    pred = rng.normal(size=(40, HORIZON, 6))

    def stat(p):
        w = WindowLatents(fused, p, fused, None, None, None, {}, np.zeros(40))
        return A.representation_stats(_toy_clips_for_stats(), w, "", A.Missing("toy"))["open_loop_h8"]

    exact = pred.copy()
    exact[:, HORIZON - 1] = fused[:, 1]
    assert stat(exact)["relative_mse"] == 0.0 and stat(exact)["n"] == 40
    mean = pred.copy()
    mean[:, HORIZON - 1] = fused[:, 1].mean(0)
    assert stat(mean)["relative_mse"] == pytest.approx(1.0)
    assert stat(pred)["relative_mse"] > 1.0  # an unrelated guess is worse than the mean
    missing = A.representation_stats(_toy_clips_for_stats(), None, "no windows", A.Missing("toy"))
    assert isinstance(missing["open_loop_h8"]["relative_mse"], A.Missing)


def _toy_clips_for_stats():
    from eval.diagnose.collect import collect_clips

    return collect_clips(_toy_model(False), _toy_batches())


def _windows(pred, swapped):
    from eval.diagnose.collect import WindowLatents

    n = len(pred)
    return WindowLatents(
        pred[:, :2], pred, pred[:, :2], None, None, None, {}, np.zeros(n), pred_swapped=swapped
    )


def test_context_use_is_zero_for_a_rollout_of_the_actions_alone_and_one_for_unrelated_starts():
    from eval.diagnose import analyze as A
    from eval.diagnose.collect import HORIZON

    rng = np.random.default_rng(5)
    pred = rng.normal(size=(4000, HORIZON, 6))
    blind = A._context_use(_windows(pred, pred.copy()), "")
    assert all(blind[f"h{h + 1}"] == 0.0 for h in range(HORIZON)) and blind["n"] == 4000
    unrelated = A._context_use(_windows(pred, rng.normal(size=pred.shape)), "")
    assert all(abs(unrelated[f"h{h + 1}"] - 1.0) < 0.05 for h in range(HORIZON))
    half = pred.copy()
    half[:, -1] = 0.5 * pred[:, -1] + 0.5 * rng.normal(size=pred[:, -1].shape)  # half of h8 from the start
    assert 0.0 < A._context_use(_windows(pred, half), "")["h8"] < 1.0
    swapped = pred.copy()
    swapped[:10] = np.nan  # windows alone in their batch have no other start: left out
    assert A._context_use(_windows(pred, swapped), "")["n"] == 3990
    assert isinstance(A._context_use(None, "no windows")["h8"], A.Missing)
    warned = A.warnings({"context_use": blind, "zg": {"feature_std": 1.0}, "zo": {"erank": None},
                         "fused": {"erank": None}}, {}, {}, None)  # fmt: skip
    assert any("hardly depends on where it starts" in w for w in warned), warned


def test_collected_windows_roll_each_window_s_actions_out_from_another_start():
    from eval.diagnose import analyze as A
    from eval.diagnose.collect import HORIZON, collect_windows

    wm = _toy_model(False)
    w = collect_windows(wm, _toy_batches(b=4, t=1 + HORIZON))
    assert w.pred_swapped.shape == w.pred.shape
    own = A._context_use(w, "")
    assert own["n"] == 12 and own["h1"] > 0.05  # the toy predictor reads its start
    # a rollout of the actions alone
    wm.predictor.rollout = lambda z, a, *rest: torch.cumsum(a, 1).repeat(1, 1, z.shape[-1] // 2)
    assert A._context_use(collect_windows(wm, _toy_batches(b=4, t=1 + HORIZON)), "")["h1"] == 0.0


def test_corrector_effect_is_zero_for_the_identity_and_missing_without_an_ssm():
    """``perturbation.correction_fused``: the fused latent's change when Zhat_g is replaced by Z_g.
    The zero-initialised residual head makes the corrector the identity (A.2.1): exactly 0; a filled
    one moves z_f, and by at most what the bound gamma lets through; no SSM: a reason, not a number."""
    import torch

    from eval.diagnose import analyze as A
    from eval.diagnose.collect import collect_clips
    from tests.data_factories import tiny_planning_model

    wm = _toy_model(False)
    filled = A.perturbation(collect_clips(wm, _toy_batches()))
    assert 0.0 < filled["correction_fused"] < filled["delta_fused"]
    assert filled["correction_pred"] > 0.0
    with torch.no_grad():
        wm.corrector.lin_r.weight.zero_()
        wm.corrector.lin_r.bias.zero_()
    identity = A.perturbation(collect_clips(wm, _toy_batches()))
    assert identity["correction_fused"] == 0.0 and identity["correction_pred"] == 0.0
    assert identity["delta_fused"] > 0.01  # the geometry itself still moves the fused latent
    no_ssm = A.perturbation(collect_clips(tiny_planning_model(ablation="no_ssm"), _toy_batches()))
    assert isinstance(no_ssm["correction_fused"], A.Missing) and isinstance(no_ssm["delta_fused"], float)


def test_corrector_effect_by_group_is_the_mean_over_that_group_s_clips():
    """``perturbation.correction_fused_by_group``: correction_fused over each group's clips, with
    the clip count; a group with no clip has a reason; without groups, a reason."""
    from eval.diagnose import analyze as A
    from eval.diagnose.collect import collect_clips

    c = collect_clips(_toy_model(False), _toy_batches())
    n = c.correction_fused.shape[0]
    first = np.arange(n) < n // 2
    by = A.perturbation(c, {"aligned": first, "inconsistent": ~first, "noise": np.zeros(n, bool)})
    by = by["correction_fused_by_group"]
    assert by["aligned"] == float(c.correction_fused[: n // 2].mean()) and by["aligned_clips"] == n // 2
    assert by["inconsistent"] == float(c.correction_fused[n // 2 :].mean())
    assert isinstance(by["noise"], A.Missing) and by["noise_clips"] == 0
    assert isinstance(A.perturbation(c)["correction_fused_by_group"], A.Missing)


def test_clip_groups_follow_the_scorer_s_groups_of_each_condition():
    """:func:`eval.diagnose.collect.clip_groups` reads each condition's factors from the views and
    applies ``eval.score.group_masks``; a condition the views do not name is in no group."""
    from types import SimpleNamespace

    import polars as pl

    from eval.diagnose.collect import clip_groups

    views = pl.DataFrame({
        "condition": ["aligned-canonical", "surprise_static_obstacle+deformable", "gaussian", "gaussian"],
        "group": ["aligned", "inconsistent", "inconsistent", "inconsistent"],
        "geometry": [None, "surprise_static_obstacle", None, None],
        "deformable": [False, True, False, False],
        "noise": [None, None, "gaussian", "gaussian"],
    })  # fmt: skip
    ds = SimpleNamespace(tables=SimpleNamespace(views=views))
    g = clip_groups(ds, ["gaussian", "aligned-canonical", "surprise_static_obstacle+deformable", "unknown"])
    assert g["aligned"].tolist() == [False, True, False, False]
    assert g["inconsistent"].tolist() == [True, False, True, False]
    assert g["geometry"].tolist() == [False, False, True, False]
    assert g["deformation"].tolist() == [False, False, True, False]
    assert g["noise"].tolist() == [True, False, False, False]
    assert g["multi_factor"].tolist() == [False, False, True, False]

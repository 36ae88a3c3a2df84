"""Visual corruptions against the formulas of paper A.1.4."""

from __future__ import annotations

import dataclasses
import hashlib
import math
import subprocess
import sys
import time

import numpy as np
import pytest

from goinav_sim import corruptions as cr
from goinav_sim.condition import noises
from goinav_sim.corruptions import (
    CorruptionParams,
    apply_corruption,
    apply_corruption_batch,
    distortion_grid,
    gaussian_noise,
    occlusion_ellipse,
    occlusion_layers,
    sample_corruption,
)

H = W = 256
KINDS = ("gaussian", "occlusion", "distortion")
# The conformance tests below run over every registered noise, so a new noise file is covered by them.
REGISTERED = noises()


def _image(seed: int = 0, h: int = H, w: int = W) -> np.ndarray:
    return np.random.default_rng([seed, 99]).integers(0, 256, (h, w, 3), dtype=np.uint8)


def _ramp() -> np.ndarray:
    """Value j in column j (a horizontal ramp): bilinear sampling returns the sampled column."""
    return np.broadcast_to(np.arange(W, dtype=np.uint8)[None, :, None], (H, W, 3)).copy()


# --------------------------------------------------------------------------------------------------
# Parameters


def test_parameter_ranges_over_many_seeds():
    g = [sample_corruption("gaussian", s, s % 37) for s in range(600)]
    sigma = np.array([p.sigma for p in g])
    assert sigma.min() >= 0.10 and sigma.max() <= 0.40
    assert abs(sigma.mean() - 0.25) < 0.01 and sigma.min() < 0.11 and sigma.max() > 0.39

    o = [sample_corruption("occlusion", s, s % 37) for s in range(600)]
    aspect = np.array([p.aspect for p in o])
    assert aspect.min() >= 2 and aspect.max() <= 5
    # log-uniform: log(aspect) is uniform on [log 2, log 5], so the median is sqrt(10)
    assert abs(np.median(aspect) - math.sqrt(10)) < 0.15
    angle = np.array([p.angle_deg for p in o])
    assert angle.min() >= -20 and angle.max() <= 20 and abs(angle.mean()) < 1.5
    opacity = np.array([p.opacity for p in o])
    assert opacity.min() >= 0.90 and opacity.max() <= 0.99
    feather = np.array([p.feather for p in o])
    assert feather.min() >= 0.08 and feather.max() <= 0.18
    cx = np.array([p.center_x for p in o])
    assert cx.min() >= 0 and cx.max() <= 1 and abs(cx.mean() - 0.5) < 0.04
    cy = np.array([p.center_y for p in o])
    assert cy.min() >= 0 and cy.max() <= 1
    assert abs(np.median(cy) - 0.5) < 0.03 and 0.20 < cy.std() < 0.25

    d = [sample_corruption("distortion", 0, layout) for layout in range(600)]
    s = np.array([p.strength for p in d])
    assert np.abs(s).min() >= 0.03 and np.abs(s).max() <= 0.12
    assert np.all((s > 0) == (np.arange(600) % 2 == 0))  # even layouts pincushion, odd barrel
    assert (s > 0).sum() == 300


def test_what_the_parameters_depend_on():
    assert sample_corruption(None, 42, 3) is None
    for kind in KINDS:
        assert sample_corruption(kind, 42, 3) == sample_corruption(kind, 42, 3)
    # Per rollout: seed and layout both matter for gaussian and occlusion.
    for kind in ("gaussian", "occlusion"):
        assert sample_corruption(kind, 42, 3) != sample_corruption(kind, 43, 3)
        assert sample_corruption(kind, 42, 3) != sample_corruption(kind, 42, 4)
    # Per layout: the distortion ignores the seed.
    assert sample_corruption("distortion", 42, 3) == sample_corruption("distortion", 44, 3)
    assert sample_corruption("distortion", 42, 3) != sample_corruption("distortion", 42, 5)


@pytest.mark.parametrize(
    "args",
    [("blur", 1, 1), ("gaussian", -1, 0), ("gaussian", 1, -2), ("gaussian", 1.5, 0), ("gaussian", True, 0)],
)
def test_bad_sampling_arguments(args):
    with pytest.raises(ValueError):
        sample_corruption(*args)


def test_params_round_trip_through_stored_types():
    for kind in REGISTERED:
        p = sample_corruption(kind, 42, 7)
        d = dataclasses.asdict(p)
        stored = {
            k: (np.int64(v) if k == "seed" else np.float32(v) if k == "opacity" else v) for k, v in d.items()
        }
        stored["sigma"] = np.float64(d["sigma"])
        q = CorruptionParams(**{**stored, "opacity": d["opacity"]})
        assert q == p and hash(q) == hash(p) and type(q.seed) is int
        assert type(CorruptionParams(**stored).opacity) is float


def test_bad_params_and_frames():
    with pytest.raises(ValueError):
        CorruptionParams("blur")
    with pytest.raises(ValueError):
        CorruptionParams("distortion", strength=0.17)
    with pytest.raises(ValueError):
        CorruptionParams("gaussian", sigma=float("nan"))
    p = sample_corruption("gaussian", 1, 1)
    with pytest.raises(ValueError):
        apply_corruption(_image().astype(np.float32), p, 0)
    with pytest.raises(ValueError):
        apply_corruption(_image()[..., :2], p, 0)
    with pytest.raises(ValueError):
        apply_corruption(_image(), p, -1)
    img = _image()
    assert apply_corruption(img, None, 5) is img
    assert apply_corruption_batch(img[None], None) is not None


# --------------------------------------------------------------------------------------------------
# Gaussian sensor noise


def test_gaussian_noise_statistics_and_freshness():
    p = CorruptionParams("gaussian", seed=123, sigma=0.3)
    e0 = gaussian_noise(p, 0, (H, W, 3))
    e1 = gaussian_noise(p, 1, (H, W, 3))
    assert e0.dtype == np.float32
    assert abs(e0.std() - 0.3) < 0.003 and abs(e0.mean()) < 0.003
    # fresh noise every frame, independent of the previous one
    assert abs(np.corrcoef(e0.ravel(), e1.ravel())[0, 1]) < 0.01
    # identical for the same (seed, frame), different for another rollout seed
    assert gaussian_noise(p, 1, (H, W, 3)).tobytes() == e1.tobytes()
    other = CorruptionParams("gaussian", seed=124, sigma=0.3)
    assert gaussian_noise(other, 1, (H, W, 3)).tobytes() != e1.tobytes()
    # per pixel and channel: the three channels of a pixel are independent too
    assert abs(np.corrcoef(e0[..., 0].ravel(), e0[..., 1].ravel())[0, 1]) < 0.02  # 5 standard errors


def test_gaussian_on_mid_grey_matches_the_formula():
    grey = np.full((H, W, 3), 128, dtype=np.uint8)
    p = CorruptionParams("gaussian", seed=5, sigma=0.10)  # 5 sigma from either bound: no clipping
    out = apply_corruption(grey, p, 7)
    added = (out.astype(np.float64) - 128) / 255
    assert abs(added.std() - 0.10) < 0.002 and abs(added.mean()) < 0.002
    expected = np.rint(
        np.clip(np.float32(128) / np.float32(255) + gaussian_noise(p, 7, grey.shape), 0, 1) * 255
    )
    np.testing.assert_array_equal(out, expected.astype(np.uint8))
    assert not np.array_equal(apply_corruption(grey, p, 8), out)


def test_gaussian_clipping():
    p = CorruptionParams("gaussian", seed=9, sigma=0.4)
    black = apply_corruption(np.zeros((H, W, 3), np.uint8), p, 0)
    white = apply_corruption(np.full((H, W, 3), 255, np.uint8), p, 0)
    # Half the noise pushes below 0 (or above 1) and is clipped there; the rest is rounded.
    assert 0.49 < (black == 0).mean() < 0.52
    assert 0.49 < (white == 255).mean() < 0.52
    # Clipped values equal the clipped formula, never wrap around.
    e = gaussian_noise(p, 0, (H, W, 3))
    np.testing.assert_array_equal(black, np.rint(np.clip(e, 0, 1) * 255).astype(np.uint8))


# --------------------------------------------------------------------------------------------------
# Occlusion smudge

OCC = CorruptionParams(
    "occlusion", seed=11, aspect=3.0, angle_deg=20.0, opacity=0.95, center_x=0.5, center_y=0.5, feather=0.1
)


def _rho(p: CorruptionParams) -> np.ndarray:
    cx, cy, a, b = occlusion_ellipse(p, H, W)
    t = math.radians(p.angle_deg)
    jj, ii = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    dx, dy = jj - cx, ii - cy
    return np.hypot((dx * math.cos(t) - dy * math.sin(t)) / a, (dx * math.sin(t) + dy * math.cos(t)) / b)


def test_occlusion_size_and_feathered_opacity():
    cx, cy, a, b = occlusion_ellipse(OCC, H, W)
    assert (cx, cy) == (128.0, 128.0)
    assert math.isclose(a / b, 3.0) and math.isclose(math.pi * a * b, 0.10 * H * W)
    alpha, colour = occlusion_layers(OCC, H, W)
    rho = _rho(OCC)
    t = np.clip((1 - rho) / 0.1, 0, 1)
    np.testing.assert_allclose(alpha[..., 0], 0.95 * t * t * (3 - 2 * t), atol=1e-6)
    assert np.all(alpha[rho <= 0.9] == np.float32(0.95))
    assert np.all(alpha[rho >= 1.0] == 0)
    assert abs((rho < 1).mean() - 0.10) < 0.005
    # the feather's midpoint is at half opacity
    mid = np.abs(rho - 0.95) < 0.0005
    assert mid.any() and np.allclose(alpha[mid], 0.475, atol=0.01)


def test_occlusion_angle_geometry():
    alpha, _ = occlusion_layers(OCC, H, W)
    _, _, a, b = occlusion_ellipse(OCC, H, W)
    t = math.radians(20.0)

    def at(dist, direction):
        j = 128 + dist * direction[0]
        i = 128 + dist * direction[1]
        return alpha[int(i), int(j), 0]  # the pixel whose square contains the point

    major = (math.cos(t), -math.sin(t))  # counter-clockwise as displayed (rows grow downwards)
    minor = (math.sin(t), math.cos(t))
    mirrored = (math.cos(t), math.sin(t))
    assert at(0.8 * a, major) == np.float32(0.95) and at(-0.8 * a, major) == np.float32(0.95)
    assert at(1.05 * a, major) == 0
    assert at(0.75 * b, minor) == np.float32(0.95) and at(1.2 * b, minor) == 0
    assert at(0.8 * a, mirrored) == 0  # the other angle sign would have covered this point


def test_occlusion_blend_and_untouched_outside():
    img = _image(3)
    out = apply_corruption(img, OCC, 0)
    alpha, colour = occlusion_layers(OCC, H, W)
    x = img.astype(np.float32) / 255
    expected = np.rint(np.clip(x * (1 - alpha) + alpha * colour, 0, 1) * 255).astype(np.uint8)
    assert np.abs(out.astype(int) - expected.astype(int)).max() <= 1
    # centre pixel: an opacity blend with the smudge colour
    c = x[128, 128] * 0.05 + 0.95 * colour[128, 128]
    np.testing.assert_array_equal(out[128, 128], np.rint(c * 255).astype(np.uint8))
    outside = _rho(OCC) >= 1
    np.testing.assert_array_equal(out[outside], img[outside])
    # the same on every frame
    assert apply_corruption(img, OCC, 17).tobytes() == out.tobytes()


def test_occlusion_texture():
    alpha, colour = occlusion_layers(OCC, H, W)
    inside = alpha[..., 0] > 0.9
    grey = colour[..., 0][inside]
    assert grey.std() > 0.01  # textured, not flat
    assert grey.min() >= 0.18 - 1e-6 and grey.max() <= 0.38 + 1e-6
    assert np.all(colour[..., 2] <= colour[..., 0])  # warm tint
    other = CorruptionParams(**{**OCC.__dict__, "seed": 12})
    assert not np.array_equal(occlusion_layers(other, H, W)[1], colour)
    assert occlusion_layers(CorruptionParams(**OCC.__dict__), H, W)[1].tobytes() == colour.tobytes()


def test_occlusion_centre_off_frame_edges():
    # Centres at the image edge (clip bounds of the vertical Gaussian) still give a partial smudge.
    p = CorruptionParams(**{**OCC.__dict__, "center_x": 0.0, "center_y": 1.0})
    alpha, _ = occlusion_layers(p, H, W)
    assert alpha[-1, 0, 0] == np.float32(0.95) and alpha[0, -1, 0] == 0


# --------------------------------------------------------------------------------------------------
# Radial distortion


def test_distortion_identity_at_zero():
    for h, w in [(H, W), (37, 53)]:
        img = _image(4, h, w)
        assert (
            apply_corruption(img, CorruptionParams("distortion", strength=0.0), 0).tobytes() == img.tobytes()
        )


def _hand_u(s: float, i: int, j: int) -> float:
    x = (2 * j + 1) / W - 1
    y = (2 * i + 1) / H - 1
    return ((x * (1 - s * (x * x + y * y)) + 1) * W - 1) / 2


@pytest.mark.parametrize("s", [0.03, 0.075, 0.12])
def test_distortion_boundary_displacement(s):
    ramp = _ramp()
    out = apply_corruption(ramp, CorruptionParams("distortion", strength=s), 0)
    # Pincushion: the right boundary pixel samples |s| * 128 px towards the centre: 3.8 to 15.4 px,
    # the paper's "approximately 4 to 15 pixels of horizontal displacement at the image boundary".
    u = _hand_u(s, 128, 255)
    assert out[128, 255, 0] == round(u)
    assert abs((255 - u) - s * 128) < 0.3
    assert 3.5 <= 255 - out[128, 255, 0] <= 16
    u_grid, v_grid = distortion_grid(s, H, W)
    assert math.isclose(u_grid[128, 255], u, rel_tol=0, abs_tol=1e-9)


def test_barrel_versus_pincushion():
    ramp = _ramp()
    pin = apply_corruption(ramp, CorruptionParams("distortion", strength=0.1), 0)
    barrel = apply_corruption(ramp, CorruptionParams("distortion", strength=-0.1), 0)
    for j in (200, 230):  # right half
        assert pin[128, j, 0] < j < barrel[128, j, 0]
        assert pin[128, j, 0] == round(_hand_u(0.1, 128, j))
        assert barrel[128, j, 0] == round(_hand_u(-0.1, 128, j))
    for j in (20, 55):  # left half, mirrored
        assert barrel[128, j, 0] < j < pin[128, j, 0]
    assert sample_corruption("distortion", 0, 2).strength > 0  # even layout: pincushion
    assert sample_corruption("distortion", 0, 3).strength < 0  # odd layout: barrel


def test_distortion_border_padding():
    img = _image(5)
    barrel = apply_corruption(img, CorruptionParams("distortion", strength=-0.12), 0)
    # Barrel samples beyond the frame; border padding repeats the edge pixels there.
    for i, j in [(0, 0), (0, W - 1), (H - 1, 0), (H - 1, W - 1)]:
        np.testing.assert_array_equal(barrel[i, j], img[i, j])
    u, _ = distortion_grid(-0.12, H, W)
    beyond = u[:, -1] > W - 1  # samples past the last column
    assert beyond.sum() > 100
    ramp = apply_corruption(_ramp(), CorruptionParams("distortion", strength=-0.12), 0)
    assert np.all(ramp[beyond, -1, 0] == 255)


def test_distortion_matches_torch_grid_sample():
    torch = pytest.importorskip("torch")
    torch.set_num_threads(1)
    img = _image(6)
    x = img.astype(np.float32) / 255
    for s in (0.12, -0.12, 0.05):
        ours = cr._corrupt_unit(x.copy(), CorruptionParams("distortion", strength=s), 0)
        u, v = distortion_grid(s, H, W)
        grid = np.stack([(2 * u + 1) / W - 1, (2 * v + 1) / H - 1], axis=-1)[None]
        ref = torch.nn.functional.grid_sample(
            torch.from_numpy(x).permute(2, 0, 1)[None],
            torch.from_numpy(grid).float(),
            mode="bilinear",
            padding_mode="border",
            align_corners=False,
        )[0].permute(1, 2, 0)
        np.testing.assert_allclose(ours, ref.numpy(), atol=1e-4)


# --------------------------------------------------------------------------------------------------
# Determinism, batches, speed


@pytest.mark.parametrize("kind", REGISTERED)
def test_batch_equals_frame_by_frame(kind):
    frames = np.stack([_image(t, 64, 80) for t in range(4)])
    p = sample_corruption(kind, 42, 7)
    batch = apply_corruption_batch(frames, p, first_frame_index=10)
    for t in range(4):
        assert batch[t].tobytes() == apply_corruption(frames[t], p, 10 + t).tobytes()
    assert apply_corruption_batch(frames, p, 10).tobytes() == batch.tobytes()


@pytest.mark.parametrize("kind", REGISTERED)
def test_every_kind_changes_pixels_and_is_deterministic(kind):
    img = _image(8)
    p = sample_corruption(kind, 42, 7)
    a = apply_corruption(img, p, 3)
    assert a.dtype == np.uint8 and a.shape == img.shape
    assert not np.array_equal(a, img)
    assert apply_corruption(img.copy(), sample_corruption(kind, 42, 7), 3).tobytes() == a.tobytes()
    # the input is never modified
    assert img.tobytes() == _image(8).tobytes()


_HASH_SCRIPT = """
import hashlib, numpy as np
from goinav_sim.corruptions import apply_corruption, sample_corruption
img = np.random.default_rng([8, 99]).integers(0, 256, (256, 256, 3), dtype=np.uint8)
h = hashlib.sha256()
for kind in ("gaussian", "occlusion", "distortion"):
    for layout in (6, 7):
        p = sample_corruption(kind, 42, layout)
        h.update(repr(p).encode())
        for t in range(3):
            h.update(apply_corruption(img, p, t).tobytes())
print(h.hexdigest())
"""


def test_deterministic_in_a_second_process():
    img = _image(8)
    h = hashlib.sha256()
    for kind in KINDS:
        for layout in (6, 7):
            p = sample_corruption(kind, 42, layout)
            h.update(repr(p).encode())
            for t in range(3):
                h.update(apply_corruption(img, p, t).tobytes())
    out = subprocess.run([sys.executable, "-c", _HASH_SCRIPT], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == h.hexdigest()


def test_speed_report():
    img = _image(9)
    report = []
    for kind in KINDS:
        p = sample_corruption(kind, 42, 2)
        apply_corruption(img, p, 0)  # first call builds the cached masks and grids
        ts = []
        for t in range(30):
            t0 = time.perf_counter()
            apply_corruption(img, p, t)
            ts.append(time.perf_counter() - t0)
        report.append(f"{kind} {np.median(ts) * 1e3:.2f} ms (best {min(ts) * 1e3:.2f})")
    print("\nper 256x256 frame: " + ", ".join(report))

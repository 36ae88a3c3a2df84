"""``GoinavEnv``: the GOI-NAV benchmark as a Gymnasium environment (paper 4, A.1.1-A.1.4).

Task: reach the goal on the far side of the central barrier (z > 0) from the start (z < 0) within
``max_blocks`` = 60 action blocks. The job dict (:mod:`goinav_sim.jobs`) fixes the layout, the
physical scene, the map the prior is built from and the visual corruption; nothing else is random.
Success: within ``success_radius`` = 0.35 m of the goal after a block (``terminated``);
``truncated`` after ``max_blocks`` blocks. ``reset(seed=s, options={"job": job})``; observations
``rgb``, ``prior`` (1024, 5), ``goal_rgb``; ``info`` ``position``, ``goal``, ``block``, ``collided``,
``clipped``, ``distance``. Same job, seed and actions give bit-identical observations.

Scene versions (docs/scene.md): ``scene_version=2`` (default) is goinav-v2's room, 1 goinav-v1's;
registered as ``GoinavNav-v1`` and ``GoinavNav-v2`` on import (this module imports no sapien itself).
The contract: docs/contracts.md, section "Simulator API"; reset, observations, privileged state and
timings in detail: docs/simulator.md, section "The environment (GoinavEnv)".
"""

from __future__ import annotations

import copy
import math
import time
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from goinav_sim import constants as C
from goinav_sim.agent import Agent, ControllerConfig, run_block
from goinav_sim.camera import CameraModel, EgoCamera, OverheadCamera
from goinav_sim.scene import LATEST_SCENE, GoinavScene, RenderConfig, check_scene_version, get_materials

ENV_IDS = {1: "GoinavNav-v1", 2: "GoinavNav-v2"}
"""Gymnasium ids by scene version (a new look of the room is a new id, never an in-place change)."""
ENV_ID = ENV_IDS[LATEST_SCENE]

_PRIOR_SLACK = 1e-3  # float32 rounding room on the query's |xyz| <= 1 m


class GoinavEnv(gym.Env):
    """GOI-NAV in SAPIEN (see the module docstring for the task card and the API)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": round(1.0 / C.BLOCK_SECONDS, 3)}

    def __init__(
        self,
        render_mode: str | None = None,
        render_config: RenderConfig | str = "default",
        controller: ControllerConfig | None = None,
        scene_version: int = LATEST_SCENE,
    ) -> None:
        self.scene_version = check_scene_version(scene_version)
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.render_mode = render_mode
        self.render_config = (
            RenderConfig.preset(render_config) if isinstance(render_config, str) else render_config
        )
        self.controller = controller or ControllerConfig()
        self.camera_model = CameraModel()
        s = C.IMAGE_SIZE
        lo = np.tile(
            np.array([-1 - _PRIOR_SLACK, -_PRIOR_SLACK, -1 - _PRIOR_SLACK, 0, 0], np.float32),
            (C.PRIOR_QUERY_POINTS, 1),
        )
        hi = np.tile(
            np.array([1 + _PRIOR_SLACK, 1 + _PRIOR_SLACK, 1 + _PRIOR_SLACK, 1, 1], np.float32),
            (C.PRIOR_QUERY_POINTS, 1),
        )
        self.observation_space = spaces.Dict(
            {
                "rgb": spaces.Box(0, 255, (s, s, 3), np.uint8),
                "prior": spaces.Box(lo, hi, dtype=np.float32),
                "goal_rgb": spaces.Box(0, 255, (s, s, 3), np.uint8),
            }
        )
        self.action_space = spaces.Box(-C.MAX_ACTION, C.MAX_ACTION, (2,), np.float32)
        self._job: dict | None = None
        self._gscene: GoinavScene | None = None
        self.timings = {"physics": 0.0, "render": 0.0, "prior": 0.0, "corruption": 0.0, "step": 0.0}
        self.steps_timed = 0

    # ---- privileged, read-only state

    @property
    def job(self) -> dict:
        """A copy of the current (validated) job."""
        self._need_reset()
        return copy.deepcopy(self._job)

    @property
    def position(self) -> tuple[float, float]:
        self._need_reset()
        return self._agent.position

    @property
    def goal(self) -> tuple[float, float]:
        self._need_reset()
        return (float(self._job["goal_x"]), float(self._job["goal_z"]))

    @property
    def block(self) -> int:
        self._need_reset()
        return self._block

    @property
    def episode_seed(self) -> int:
        self._need_reset()
        return self._seed

    @property
    def curtain_angles(self) -> np.ndarray:
        """Hinge angles (rad) of every curtain's slats, concatenated (empty without a curtain)."""
        self._need_reset()
        return np.concatenate([c.angles() for c in self._gscene.curtains] or [np.zeros(0)])

    @property
    def dynamic_positions(self) -> list[tuple[float, float]]:
        self._need_reset()
        return self._gscene.dynamic_positions()

    @property
    def sim(self) -> GoinavScene:
        """The SAPIEN scene wrapper (for tests and tools; do not mutate during an episode)."""
        self._need_reset()
        return self._gscene

    def _need_reset(self) -> None:
        if self._gscene is None:
            raise RuntimeError("call reset() before using the environment")

    # ---- Gymnasium API

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        from goinav_sim.corruptions import sample_corruption
        from goinav_sim.jobs import default_job, validate_job
        from goinav_sim.prior import PriorQuery

        super().reset(seed=seed)
        if seed is None:
            seed = int(self.np_random.integers(0, 2**31 - 1))
        if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
            raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
        options = dict(options or {})
        unknown = set(options) - {"job"}
        if unknown:
            raise ValueError(f"unknown reset options {sorted(unknown)}; the only option is 'job'")
        job = options.get("job")
        job = default_job(int(seed)) if job is None else validate_job(dict(job))
        _check_start_is_free(job)
        self.close()
        self._seed = int(seed)
        self._job = job
        self._gscene = GoinavScene(job, self.render_config, self.scene_version)
        mats = get_materials(self.scene_version)
        self._agent = Agent(self._gscene.scene, job["start_x"], job["start_z"], mats.agent, self.controller)
        self._camera = EgoCamera(self._gscene.scene, self.render_config.shader_dir, self.camera_model)
        self._overhead: dict[tuple[int, float], OverheadCamera] = {}
        self._prior = PriorQuery.from_boxes(job["map_boxes"])
        self._corruption = sample_corruption(job["noise"], self._seed, job["layout_id"])
        self._block = 0
        self._goal_rgb = self._render_ego((job["goal_x"], job["goal_z"]))
        self._goal_rgb.setflags(write=False)
        obs = self._observe()
        return obs, self._info(collided=False, clipped=False)

    def step(self, action):
        self._need_reset()
        t0 = time.perf_counter()
        phys: list[float] = []
        result = run_block(self._gscene, self._agent, action, self._block, step_times=phys)
        self.timings["physics"] += sum(phys)
        self._block += 1
        obs = self._observe()
        info = self._info(collided=result.collided, clipped=result.clipped)
        terminated = bool(info["distance"] <= self._job["success_radius"])
        truncated = bool(self._block >= self._job["max_blocks"])
        self.timings["step"] += time.perf_counter() - t0
        self.steps_timed += 1
        return obs, 1.0 if terminated else 0.0, terminated, truncated, info

    def observe_at(self, x: float, z: float) -> dict[str, np.ndarray]:
        """The observation (``rgb``, ``prior``, ``goal_rgb``, as :meth:`step` returns) the agent would
        get standing at (x, z) now, under this episode's condition and block clock, without moving it
        (``goinav diagnose``'s encoded finals: a perfect predictor's planning cost)."""
        from goinav_sim.corruptions import apply_corruption

        self._need_reset()
        rgb = self._render_ego((float(x), float(z)))
        if self._corruption is not None:
            rgb = apply_corruption(rgb, self._corruption, self._block)
        return {"rgb": rgb, "prior": self._prior.query(float(x), float(z)), "goal_rgb": self._goal_rgb.copy()}

    def render(self):
        """The overhead view (uint8 (S, S, 3), S = render_config.overhead_size), agent visible."""
        return self.render_overhead()

    def render_overhead(self, size: int | None = None, half_extent: float | None = None) -> np.ndarray:
        """An orthographic top-down view, ``size`` pixels square, ``2 * half_extent`` m wide around the
        room centre (defaults: ``render_config.overhead_size`` and the whole room with its walls)."""
        from goinav_sim.camera import OVERHEAD_HALF

        self._need_reset()
        key = (int(size or self.render_config.overhead_size), float(half_extent or OVERHEAD_HALF))
        if not (16 <= key[0] <= 2048 and 0.1 <= key[1] <= 20.0):
            raise ValueError(
                f"overhead size must be in [16, 2048] px and half extent in [0.1, 20] m, got {key}"
            )
        cam = self._overhead.get(key)
        if cam is None:
            cam = self._overhead[key] = OverheadCamera(
                self._gscene.scene, self.render_config.shader_dir, *key
            )
        self._agent.set_visible(True)
        self._gscene.set_ceiling_visible(False)
        img = cam.rgb()
        self._gscene.set_ceiling_visible(True)
        return img

    def close(self) -> None:
        # Drop the scene (the renderer stays alive process-wide: goinav_sim.scene.get_renderer).
        self._gscene = None
        self._agent = self._camera = None
        self._overhead = {}

    # ---- internals

    def _render_ego(self, xz) -> np.ndarray:
        t0 = time.perf_counter()
        self._agent.set_visible(False)
        self._camera.place(xz)
        img = self._camera.rgb()
        self.timings["render"] += time.perf_counter() - t0
        return img

    def _observe(self) -> dict[str, np.ndarray]:
        from goinav_sim.corruptions import apply_corruption

        x, z = self._agent.position
        t0 = time.perf_counter()
        self._agent.set_visible(False)
        self._camera.place((x, z))
        self._camera.submit()
        t1 = time.perf_counter()
        # the prior query runs on this thread while the renderer's threads draw the frame
        prior = self._prior.query(x, z)
        t2 = time.perf_counter()
        rgb = self._camera.collect_rgb()
        t3 = time.perf_counter()
        if self._corruption is not None:
            rgb = apply_corruption(rgb, self._corruption, self._block)
        t4 = time.perf_counter()
        self.timings["render"] += (t1 - t0) + (t3 - t2)
        self.timings["prior"] += t2 - t1
        self.timings["corruption"] += t4 - t3
        return {"rgb": rgb, "prior": prior, "goal_rgb": self._goal_rgb.copy()}

    def _info(self, collided: bool, clipped: bool) -> dict[str, Any]:
        x, z = self._agent.position
        gx, gz = self.goal
        return {
            "position": (x, z),
            "goal": (gx, gz),
            "block": int(self._block),
            "collided": bool(collided),
            "clipped": bool(clipped),
            "distance": float(math.hypot(x - gx, z - gz)),
        }


def _check_start_is_free(job: dict) -> None:
    """A start inside a physical box would be thrown out by PhysX's depenetration: refuse it."""
    sx, sz = job["start_x"], job["start_z"]
    for n, b in enumerate(job["physical_boxes"]):
        dx = max(abs(sx - b["cx"]) - b["size_x"] / 2, 0.0)
        dz = max(abs(sz - b["cz"]) - b["size_z"] / 2, 0.0)
        if math.hypot(dx, dz) < C.AGENT_RADIUS:
            raise ValueError(
                f"the start ({sx:.3f}, {sz:.3f}) puts the agent (radius {C.AGENT_RADIUS} m) inside "
                f"physical_boxes[{n}] ({b['kind']} at ({b['cx']:.3f}, {b['cz']:.3f}))"
            )


for _version, _id in ENV_IDS.items():
    if _id not in gym.registry:
        gym.register(id=_id, entry_point="goinav_sim.env:GoinavEnv", kwargs={"scene_version": _version})

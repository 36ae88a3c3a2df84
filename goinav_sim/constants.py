"""Numbers of the GOI-NAV benchmark, each in one place, cited by paper section.

Paper: the GeoMamba-WM paper (docs/contracts.md names it). World frame (docs/contracts.md, section
"Coordinates and units"): metres, y up, the agent moves in the x-z plane, the room interior is
x, z in [-4, 4]; start side z < 0, goal side z > 0.
"""

import math

# A.1.1 Base layout: an 8 m x 8 m bounded room.
ROOM_HALF = 4.0
WALL_HEIGHT = 2.5
WALL_THICKNESS = 0.2  # outside the interior; the interior stays exactly [-4, 4]^2

# A.1.1 Central barrier.
BARRIER_HEIGHT = 2.0
BARRIER_THICKNESS = 0.04
BARRIER_WIDTH_RANGE = (1.0, 1.3)
BARRIER_CENTER_X_RANGE = (-0.15, 0.15)
START_X_RANGE = (-0.20, 0.20)
START_Z_RANGE = (-1.15, -1.05)
GOAL_X_RANGE = (-0.20, 0.20)
GOAL_Z_RANGE = (1.05, 1.15)

# A.1.1 Agent embodiment.
AGENT_RADIUS = 0.16
AGENT_HEIGHT = 0.8
AGENT_MASS = 10.0
AGENT_FRICTION = 0.4  # static and dynamic
AGENT_RESTITUTION = 0.0

# A.1.1 Action space and controller.
MAX_ACTION = 0.40  # |a| <= 0.4 m
SIM_HZ = 60
FRAMES_PER_BLOCK = 24  # 0.4 s of simulated time per action block
BLOCK_SECONDS = FRAMES_PER_BLOCK / SIM_HZ
MAX_DRIVE_SPEED = 2.0  # m/s

# A.1.1 Egocentric camera.
IMAGE_SIZE = 256
CAMERA_FOVY_DEG = 75.0
CAMERA_OFFSET = (0.0, 0.72, 0.05)  # (x, y, z) from the agent's base, world frame
CAMERA_PITCH_DEG = 12.0  # downward

# A.1.1 Static semantic prior and its local query.
PRIOR_QUERY_RADIUS = 1.0
PRIOR_QUERY_POINTS = 1024
PRIOR_COLUMNS = ("x", "y", "z", "walkable", "deformable")
BOX_KINDS = ("rigid", "deformable", "dynamic")  # box struct (docs/contracts.md) `kind`

# A.1.2 Geometric inconsistencies.
SHUFFLE_MAX = 0.4  # per-axis displacement bound of the shuffled barrier
STATIC_OBSTACLE_SIZE = (0.7, 0.08, 2.0)  # width (x), thickness (z), height
STATIC_OBSTACLE_Z = 0.55
STATIC_OBSTACLE_OFFSET = 0.95  # x_o = x_w + s * 0.95, s in {-1, 0, 1}
DYNAMIC_OBSTACLE_WIDTH = 1.10
DYNAMIC_OBSTACLE_Z = 0.75
DYNAMIC_OBSTACLE_AMPLITUDE = 0.85
DYNAMIC_OBSTACLE_PERIOD_BLOCKS = 16
# Our choice (A.1.2 gives only the width): the static obstacle's cross-section, so only motion differs.
DYNAMIC_OBSTACLE_THICKNESS = 0.08
DYNAMIC_OBSTACLE_HEIGHT = 2.0

# A.1.5 Oracle planning.
GRID_RESOLUTION = 0.05
PLANNER_CLEARANCE = 0.07  # beyond the agent radius
WAYPOINT_NOISE_SD = 0.035

# 4, A.1.7 Evaluation.
SUCCESS_RADIUS = 0.35
MAX_BLOCKS = 60
EVAL_SEEDS = (42, 43, 44)


def dynamic_obstacle_x(block: int) -> float:
    """Centre x of the surprise dynamic obstacle at action block ``block`` (A.1.2)."""
    return DYNAMIC_OBSTACLE_AMPLITUDE * math.sin(2.0 * math.pi * block / DYNAMIC_OBSTACLE_PERIOD_BLOCKS)

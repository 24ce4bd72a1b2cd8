"""Point clouds from simulated depth cameras, in the world frame.

Each camera's depth image (metres along the optical axis, upright: row 0 at the top) is
back-projected with the camera's intrinsics (MuJoCo's vertical field of view ``cam_fovy``,
square pixels, principal point at the image centre) and its pose in the world
(``data.cam_xpos``, ``data.cam_xmat``). MuJoCo cameras follow the OpenGL convention: x to the
right, y up, looking along -z; so pixel (row r, column c) of an H x W image at depth d is the
camera-frame point ``d * ((c + 0.5 - W/2) / f, -(r + 0.5 - H/2) / f, -1)`` with
``f = (H/2) / tan(fovy/2)``. The clouds of all cameras are merged, cropped to a workspace box
and sampled to a fixed number of points, deterministically: the sample is a function of the
depth images and ``PointCloudConfig.seed`` only.

Needs numpy only; the simulator's ``mujoco.MjModel`` / ``mujoco.MjData`` are passed in.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

# Around the Lift table top (0.8 x 0.8 m centred on the origin, surface at z = 0.8 m): the
# table surface, the cube and the gripper, not the floor or the robot's base.
DEFAULT_WORKSPACE: tuple[tuple[float, float, float], tuple[float, float, float]] = (
    (-0.4, -0.4, 0.79),
    (0.4, 0.4, 1.3),
)
DEFAULT_CAMERAS: tuple[str, ...] = ("agentview", "sideview")
SAMPLING = ("random", "fps")
OBS_KEY = "pointcloud"


@dataclass(frozen=True)
class PointCloudConfig:
    """``num_points`` points from the depth images of ``cameras``, inside ``workspace``
    (``(xyz_min, xyz_max)`` in world metres); ``rgb`` appends colour in [0, 1] -> (N, 6).
    ``image_size`` is the render size of point-cloud cameras that are not also image cameras
    (an image camera's depth is rendered at that camera's image size). ``sampling``: "random"
    (uniform without replacement) or "fps" (farthest point sampling from a random start, over
    a random subset of at most 4 N points)."""

    num_points: int = 512
    cameras: tuple[str, ...] = DEFAULT_CAMERAS
    image_size: int = 84
    workspace: tuple[tuple[float, float, float], tuple[float, float, float]] = field(
        default=DEFAULT_WORKSPACE
    )
    rgb: bool = False
    sampling: str = "random"
    seed: int = 0

    def __post_init__(self) -> None:
        if self.num_points < 1:
            raise ValueError(f"num_points must be positive, got {self.num_points}")
        if not self.cameras:
            raise ValueError("a point cloud needs at least one camera")
        if self.sampling not in SAMPLING:
            raise ValueError(f"sampling {self.sampling!r}: one of {', '.join(SAMPLING)}")
        low, high = (np.asarray(b, dtype=float) for b in self.workspace)
        if low.shape != (3,) or high.shape != (3,) or np.any(low >= high):
            raise ValueError(
                f"workspace must be ((x, y, z) min, (x, y, z) max), got {self.workspace}"
            )
        # Normalise sequences (from JSON, argparse) to tuples so the config stays hashable.
        object.__setattr__(self, "cameras", tuple(self.cameras))
        object.__setattr__(self, "workspace", (tuple(map(float, low)), tuple(map(float, high))))

    @property
    def channels(self) -> int:
        return 6 if self.rgb else 3

    @property
    def shape(self) -> tuple[int, int]:
        return (self.num_points, self.channels)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready: tuples as lists."""
        data = asdict(self)
        data["cameras"] = list(self.cameras)
        data["workspace"] = [list(b) for b in self.workspace]
        return data

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> PointCloudConfig:
        known = {k: v for k, v in data.items() if k in cls.__dataclass_fields__}
        if "workspace" in known:
            known["workspace"] = tuple(tuple(b) for b in known["workspace"])
        return cls(**known)

    def to_json(self) -> str:
        return json.dumps(self.to_dict())


def focal_length(fovy_deg: float, height: int) -> float:
    """Focal length in pixels of a camera with vertical field of view ``fovy_deg``."""
    return 0.5 * height / float(np.tan(np.deg2rad(fovy_deg) / 2))


def camera_rays(fovy_deg: float, height: int, width: int) -> np.ndarray:
    """(H*W, 3) camera-frame (OpenGL convention) points at depth 1, row-major from the top."""
    f = focal_length(fovy_deg, height)
    rows, cols = np.meshgrid(np.arange(height), np.arange(width), indexing="ij")
    x = (cols + 0.5 - width / 2) / f
    y = -(rows + 0.5 - height / 2) / f
    return np.stack([x, y, -np.ones_like(x)], axis=-1).reshape(-1, 3)


def depth_to_world(
    depth: np.ndarray, rays: np.ndarray, cam_pos: np.ndarray, cam_mat: np.ndarray
) -> np.ndarray:
    """World points (H*W, 3) of an upright depth image (H, W) or (H, W, 1) in metres."""
    d = np.asarray(depth, dtype=np.float64).reshape(-1, 1)
    local = rays * d
    return local @ np.asarray(cam_mat, dtype=np.float64).reshape(3, 3).T + np.asarray(cam_pos)


def in_box(
    points: np.ndarray, workspace: tuple[tuple[float, ...], tuple[float, ...]]
) -> np.ndarray:
    low, high = (np.asarray(b) for b in workspace)
    return np.all((points >= low) & (points <= high), axis=1)


def farthest_point_sampling(points: np.ndarray, k: int, rng: np.random.Generator) -> np.ndarray:
    """Indices of ``k`` points (``k <= len(points)``), each the farthest from those before,
    starting from a random one."""
    p = np.ascontiguousarray(points, dtype=np.float32)
    idx = np.empty(k, dtype=np.int64)
    idx[0] = rng.integers(len(p))
    diff = p - p[idx[0]]
    dist = np.einsum("ij,ij->i", diff, diff)
    for i in range(1, k):
        j = int(np.argmax(dist))
        idx[i] = j
        np.subtract(p, p[j], out=diff)
        np.minimum(dist, np.einsum("ij,ij->i", diff, diff), out=dist)
    return idx


# Farthest point sampling runs on a random subset of at most this many times k points: its
# cost grows with the candidates times k, and a whole cropped cloud holds thousands of points
# (benchmarks.render times the builder with random and farthest-point sampling).
FPS_CANDIDATES = 4


def sample_indices(
    points: np.ndarray, k: int, rng: np.random.Generator, method: str = "random"
) -> np.ndarray:
    """``k`` indices into ``points``; with fewer than ``k`` points every point is kept and the
    rest are drawn again at random (so the shape is always fixed)."""
    n = len(points)
    if n <= k:
        extra = rng.integers(n, size=k - n) if n else np.zeros(0, dtype=np.int64)
        return np.concatenate([rng.permutation(n), extra]).astype(np.int64)
    if method == "fps":
        candidates = np.arange(n)
        if n > FPS_CANDIDATES * k:
            candidates = np.sort(rng.choice(n, size=FPS_CANDIDATES * k, replace=False))
        return candidates[farthest_point_sampling(points[candidates], k, rng)]
    return np.sort(rng.choice(n, size=k, replace=False))


class PointCloudBuilder:
    """Builds ``PointCloudConfig`` clouds for one ``mujoco.MjModel``; caches the camera rays."""

    def __init__(self, model: Any, config: PointCloudConfig) -> None:
        import mujoco

        self.model = model
        self.config = config
        self.camera_ids: dict[str, int] = {}
        for name in config.cameras:
            cam_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, name)
            if cam_id < 0:
                names = [model.camera(i).name for i in range(model.ncam)]
                raise ValueError(f"point-cloud camera {name!r} not in the model; cameras: {names}")
            self.camera_ids[name] = cam_id
        self._rays: dict[tuple[int, int, int], np.ndarray] = {}

    def rays(self, camera: str, height: int, width: int) -> np.ndarray:
        cam_id = self.camera_ids[camera]
        key = (cam_id, height, width)
        if key not in self._rays:
            self._rays[key] = camera_rays(float(self.model.cam_fovy[cam_id]), height, width)
        return self._rays[key]

    def world_points(self, data: Any, camera: str, depth: np.ndarray) -> np.ndarray:
        """Every pixel of ``camera``'s upright depth image (metres) as a world point."""
        height, width = depth.shape[:2]
        cam_id = self.camera_ids[camera]
        return depth_to_world(
            depth, self.rays(camera, height, width), data.cam_xpos[cam_id], data.cam_xmat[cam_id]
        )

    def __call__(
        self,
        data: Any,
        depths: Mapping[str, np.ndarray],
        images: Mapping[str, np.ndarray] | None = None,
    ) -> np.ndarray:
        """(N, 3) or (N, 6) float32 from upright depth (metres) and, for rgb, uint8 images."""
        cfg = self.config
        clouds, colours = [], []
        for camera in cfg.cameras:
            points = self.world_points(data, camera, depths[camera])
            keep = in_box(points, cfg.workspace)
            clouds.append(points[keep])
            if cfg.rgb:
                if images is None or camera not in images:
                    raise KeyError(f"rgb point cloud: no image for camera {camera!r}")
                colours.append(np.asarray(images[camera]).reshape(-1, 3)[keep])
        points = np.concatenate(clouds)
        rng = np.random.default_rng(cfg.seed)
        out = np.zeros(cfg.shape, dtype=np.float32)
        if len(points) == 0:
            return out  # nothing inside the workspace: all zeros, shape unchanged
        idx = sample_indices(points, cfg.num_points, rng, cfg.sampling)
        out[:, :3] = points[idx]
        if cfg.rgb:
            out[:, 3:] = np.concatenate(colours)[idx] / 255.0
        return out

"""robosuite environments for the X-IL policy server: low-dim state, and on request camera
RGB, depth and point clouds.

Seeding: robosuite 1.5.2 draws every random quantity (object placement through the
placement sampler, robot joint-init noise, construction-time draws such as Lift's cube
size) from one ``numpy.random.Generator``, ``env.rng``, which the placement sampler and
the objects hold by reference. ``reset(env, seed)`` therefore overwrites that
generator's state in place, so every holder sees the reseeded stream, and then resets.

Camera observations (``make_env(cameras=...)``): ``<camera>_image`` (H, W, 3) uint8 and
``<camera>_depth`` (H, W, 1) float32 in metres along the camera's optical axis, both upright
(row 0 at the top; robosuite returns OpenGL's bottom-up rows). ``pointcloud`` (N, 3) or (N, 6)
float32 in the world frame (``clients.sim.pointcloud``). They are robosuite observables, so
``env.reset()`` and ``env.step()`` return them. Without cameras or a point cloud no renderer
is made at all. Rendering uses ``clients.sim.rendering``'s fast settings (no floor
reflection, no multisampling).
"""

from __future__ import annotations

import copy
import json
from collections.abc import Collection, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

# clients/sim/__init__.py has chosen MUJOCO_GL (egl unless the user set one) by now.
from clients.sim.pointcloud import OBS_KEY as POINTCLOUD_KEY
from clients.sim.pointcloud import PointCloudBuilder, PointCloudConfig
from clients.sim.rendering import apply_fast_rendering, gl_unavailable_reason, import_robosuite

robosuite = import_robosuite()  # errors only in its log
from robosuite import macros as rs_macros  # noqa: E402
from robosuite.utils.observables import Observable, sensor  # noqa: E402

# Arm controller shared by all tasks: OSC_POSE, delta actions in the base frame,
# 7-d action in [-1, 1] (+-1 = +-0.05 m, +-0.5 rad), gripper -1 open, +1 close.
CONTROLLER = "BASIC"
ROBOT = "Panda"
CONTROL_FREQ = 20

# Model construction draws from env.rng too (Lift samples its cube size once, at
# construction). Without a seed we still use a fixed one, so that every process
# builds the same model and reset(env, seed) alone determines the episode.
DEFAULT_BUILD_SEED = 0

IMAGE_SUFFIX = "_image"
DEPTH_SUFFIX = "_depth"


@dataclass(frozen=True)
class TaskSpec:
    """What differs between tasks; add Stack, Door, PickPlaceCan here."""

    env_name: str
    state_keys: tuple[str, ...]  # the default low-dim policy input
    low_dim_keys: tuple[str, ...]  # every low-dim observation robosuite returns
    cameras: tuple[str, ...]  # the model's cameras


TASKS: dict[str, TaskSpec] = {
    "Lift": TaskSpec(
        env_name="Lift",
        state_keys=(
            "robot0_eef_pos",  # (3,)
            "robot0_eef_quat",  # (4,) xyzw
            "robot0_gripper_qpos",  # (2,)
            "robot0_gripper_qvel",  # (2,)
            "cube_pos",  # (3,)
            "cube_quat",  # (4,) xyzw
            "gripper_to_cube_pos",  # (3,) cube_pos - eef_pos
        ),
        low_dim_keys=(
            "robot0_joint_pos",
            "robot0_joint_pos_cos",
            "robot0_joint_pos_sin",
            "robot0_joint_vel",
            "robot0_joint_acc",
            "robot0_eef_pos",
            "robot0_eef_quat",
            "robot0_eef_quat_site",
            "robot0_gripper_qpos",
            "robot0_gripper_qvel",
            "cube_pos",
            "cube_quat",
            "gripper_to_cube_pos",
            "robot0_proprio-state",
            "object-state",
        ),
        cameras=(
            "frontview",
            "birdview",
            "agentview",
            "sideview",
            "robot0_robotview",
            "robot0_eye_in_hand",
        ),
    ),
}

# Default low-dim policy input for Lift: 21 dims in total.
STATE_KEYS: tuple[str, ...] = TASKS["Lift"].state_keys


def _spec(task: str) -> TaskSpec:
    if task not in TASKS:
        raise ValueError(f"unknown task {task!r}; supported: {', '.join(sorted(TASKS))}")
    return TASKS[task]


ImageSize = int | tuple[int, int]


@dataclass(frozen=True)
class EnvOptions:
    """What an environment observes beyond the low-dim state, one entry per camera.

    ``cameras`` give ``<camera>_image`` at ``image_sizes`` (H, W); the cameras in ``depth``
    also give ``<camera>_depth``; ``pointcloud`` adds ``pointcloud``. Build one with
    :meth:`create` (friendly arguments) or :func:`env_options_for` (a model's observations).
    """

    cameras: tuple[str, ...] = ()
    image_sizes: tuple[tuple[int, int], ...] = ()
    depth: tuple[str, ...] = ()
    pointcloud: PointCloudConfig | None = None

    def __post_init__(self) -> None:
        if len(set(self.cameras)) != len(self.cameras):
            raise ValueError(f"duplicate cameras in {self.cameras}")
        if len(self.image_sizes) != len(self.cameras):
            raise ValueError("image_sizes needs one (H, W) per camera")
        for h, w in self.image_sizes:
            if h < 1 or w < 1:
                raise ValueError(f"image size must be positive, got {(h, w)}")
        missing = [c for c in self.depth if c not in self.cameras]
        if missing:
            raise ValueError(f"depth cameras {missing} are not among the cameras {self.cameras}")

    @classmethod
    def create(
        cls,
        cameras: Sequence[str] = (),
        image_size: ImageSize | Mapping[str, ImageSize] = 84,
        depth: bool | Collection[str] = False,
        pointcloud: PointCloudConfig | int | None = None,
    ) -> EnvOptions:
        """``image_size``: one size for every camera (an int or (H, W)) or one per camera;
        ``depth``: True for every camera, or the cameras that give depth; ``pointcloud``: a
        config, or a number of points with the default config."""
        cams = tuple(cameras)

        def size_of(camera: str) -> tuple[int, int]:
            size = image_size[camera] if isinstance(image_size, Mapping) else image_size
            if isinstance(size, int):
                return (size, size)
            h, w = size
            return (int(h), int(w))

        depth_cams = cams if depth is True else tuple(c for c in cams if depth and c in depth)
        if depth and depth is not True:
            unknown = [c for c in depth if c not in cams]
            if unknown:
                raise ValueError(f"depth cameras {unknown} are not among the cameras {cams}")
        cloud = (
            PointCloudConfig(num_points=pointcloud) if isinstance(pointcloud, int) else pointcloud
        )
        return cls(cams, tuple(size_of(c) for c in cams), depth_cams, cloud)

    @property
    def renders(self) -> bool:
        return bool(self.cameras) or self.pointcloud is not None

    def size(self, camera: str) -> tuple[int, int]:
        """(H, W) at which ``camera`` is rendered."""
        if camera in self.cameras:
            return self.image_sizes[self.cameras.index(camera)]
        if self.pointcloud is not None and camera in self.pointcloud.cameras:
            return (self.pointcloud.image_size, self.pointcloud.image_size)
        raise KeyError(camera)

    def observation_specs(self) -> dict[str, tuple[tuple[int, ...], str]]:
        """Observation key -> (shape, dtype) of everything beyond the low-dim state."""
        out: dict[str, tuple[tuple[int, ...], str]] = {}
        for camera, (h, w) in zip(self.cameras, self.image_sizes, strict=True):
            out[camera + IMAGE_SUFFIX] = ((h, w, 3), "uint8")
        for camera in self.depth:
            h, w = self.size(camera)
            out[camera + DEPTH_SUFFIX] = ((h, w, 1), "float32")
        if self.pointcloud is not None:
            out[POINTCLOUD_KEY] = (self.pointcloud.shape, "float32")
        return out

    def observation_keys(self) -> tuple[str, ...]:
        return tuple(self.observation_specs())

    def to_dict(self) -> dict[str, Any]:
        return {
            "cameras": list(self.cameras),
            "image_sizes": {
                c: list(s) for c, s in zip(self.cameras, self.image_sizes, strict=True)
            },
            "depth": list(self.depth),
            "pointcloud": None if self.pointcloud is None else self.pointcloud.to_dict(),
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> EnvOptions:
        cams = tuple(data.get("cameras", ()))
        sizes = data.get("image_sizes", {})
        pc = data.get("pointcloud")
        return cls(
            cams,
            tuple((int(sizes[c][0]), int(sizes[c][1])) for c in cams),
            tuple(data.get("depth", ())),
            None if pc is None else PointCloudConfig.from_dict(pc),
        )


def _field(spec: Any, name: str) -> Any:
    return spec[name] if isinstance(spec, Mapping) else getattr(spec, name)


def env_options_for(
    observation_specs: Sequence[Any],
    task: str = "Lift",
    *,
    pointcloud: PointCloudConfig | None = None,
) -> EnvOptions:
    """The environment options that produce exactly the observations a model declares.

    ``observation_specs``: objects or mappings with ``name``, ``shape`` (one frame) and
    ``dtype``, e.g. ``PolicyClient.info.observations``. ``<camera>_image`` (H, W, 3) uint8
    selects a camera at (H, W); ``<camera>_depth`` (H, W, 1) float32 its depth;
    ``pointcloud`` (N, 3) or (N, 6) float32 a point cloud of N points (``pointcloud`` gives
    the other settings: cameras, workspace, ...). Low-dim keys must be ones robosuite
    returns for ``task``. Anything else raises ``ValueError`` naming the key and listing what
    the simulator provides.
    """
    spec = _spec(task)
    images: dict[str, tuple[int, int]] = {}
    depths: dict[str, tuple[int, int]] = {}
    cloud: PointCloudConfig | None = None

    def refuse(name: str, shape: tuple[int, ...], dtype: str, why: str) -> ValueError:
        return ValueError(
            f"observation {name!r} {shape} {dtype} declared by the model: {why}. The {task} "
            f"simulator provides the low-dim keys {', '.join(spec.low_dim_keys)}; "
            f"'<camera>{IMAGE_SUFFIX}' (H, W, 3) uint8 and '<camera>{DEPTH_SUFFIX}' (H, W, 1) "
            f"float32 for the cameras {', '.join(spec.cameras)}; and {POINTCLOUD_KEY!r} "
            "(N, 3) or (N, 6) float32 (xyz, or xyz + rgb in [0, 1])"
        )

    for obs in observation_specs:
        name = str(_field(obs, "name"))
        shape = tuple(int(d) for d in _field(obs, "shape"))
        dtype = str(_field(obs, "dtype"))
        if name in spec.low_dim_keys:
            continue
        if name == POINTCLOUD_KEY:
            if len(shape) != 2 or shape[1] not in (3, 6) or dtype != "float32":
                raise refuse(name, shape, dtype, "a point cloud is (N, 3) or (N, 6) float32")
            base = pointcloud or PointCloudConfig()
            cloud = PointCloudConfig.from_dict(
                {**base.to_dict(), "num_points": shape[0], "rgb": shape[1] == 6}
            )
            continue
        for suffix, channels, want_dtype, found in (
            (IMAGE_SUFFIX, 3, "uint8", images),
            (DEPTH_SUFFIX, 1, "float32", depths),
        ):
            camera = name[: -len(suffix)]
            if name.endswith(suffix) and camera in spec.cameras:
                if len(shape) != 3 or shape[2] != channels or dtype != want_dtype:
                    raise refuse(name, shape, dtype, f"expected (H, W, {channels}) {want_dtype}")
                found[camera] = (shape[0], shape[1])
                break
        else:
            raise refuse(name, shape, dtype, "the simulator has no such observation")

    for camera, size in depths.items():
        if camera in images and images[camera] != size:
            raise ValueError(
                f"{camera}{IMAGE_SUFFIX} is {images[camera]} but {camera}{DEPTH_SUFFIX} is "
                f"{size}: a camera renders colour and depth at one size"
            )
    cameras = list(images) + [c for c in depths if c not in images]
    sizes = {**depths, **images}
    return EnvOptions(tuple(cameras), tuple(sizes[c] for c in cameras), tuple(depths), cloud)


def controller_config() -> dict[str, Any]:
    """The composite controller configuration every task uses."""
    return dict(robosuite.load_composite_controller_config(controller=CONTROLLER, robot=ROBOT))


def _render_depth(options: EnvOptions) -> tuple[str, ...]:
    """Cameras robosuite renders with depth: those asked for, and image cameras that a point
    cloud uses (their depth comes with the colour render)."""
    pc_cams = options.pointcloud.cameras if options.pointcloud is not None else ()
    return tuple(c for c in options.cameras if c in options.depth or c in pc_cams)


def env_kwargs(
    task: str,
    *,
    horizon: int = 200,
    seed: int | None = None,
    options: EnvOptions | None = None,
) -> dict[str, Any]:
    """Keyword arguments for ``robosuite.make`` (JSON-serialisable)."""
    _spec(task)
    kwargs: dict[str, Any] = {
        "robots": ROBOT,
        "controller_configs": controller_config(),
        "has_renderer": False,
        "has_offscreen_renderer": False,
        "use_camera_obs": False,
        "use_object_obs": True,
        "control_freq": CONTROL_FREQ,
        "horizon": horizon,
        # Soft resets reuse the compiled model (milliseconds instead of 0.2 s) and keep the
        # render context, with its fast settings.
        "hard_reset": False,
        "seed": DEFAULT_BUILD_SEED if seed is None else seed,
    }
    if options is not None and options.renders:
        kwargs["has_offscreen_renderer"] = True
    if options is not None and options.cameras:
        depth = _render_depth(options)
        kwargs.update(
            use_camera_obs=True,
            camera_names=list(options.cameras),
            camera_heights=[h for h, _ in options.image_sizes],
            camera_widths=[w for _, w in options.image_sizes],
            camera_depths=[c in depth for c in options.cameras],
        )
    return kwargs


def _depth_to_metres(env: Any) -> Any:
    """robosuite's normalised depth buffer [0, 1] -> metres (as camera_utils.get_real_depth_map)."""
    model = env.sim.model
    extent = float(model.stat.extent)
    near = float(model.vis.map.znear) * extent
    far = float(model.vis.map.zfar) * extent

    def convert(depth: np.ndarray) -> np.ndarray:
        return (near / (1.0 - np.asarray(depth, dtype=np.float64) * (1.0 - near / far))).astype(
            np.float32
        )

    return convert


def _add_visual_observables(env: Any, options: EnvOptions) -> None:
    """Upright images, depth in metres, and the point cloud, as robosuite observables."""
    # robosuite's default "opengl" convention returns rows bottom-up; "opencv" flips them.
    bottom_up = rs_macros.IMAGE_CONVENTION == "opengl"
    metres = _depth_to_metres(env)
    render_depth = _render_depth(options)

    def upright(image: np.ndarray) -> np.ndarray:
        return image[::-1] if bottom_up else image

    for camera in options.cameras:
        env.modify_observable(camera + IMAGE_SUFFIX, "filter", upright)
    for camera in render_depth:
        key = camera + DEPTH_SUFFIX
        env.modify_observable(key, "filter", lambda d: metres(upright(d)))
        if camera not in options.depth:
            env.modify_observable(key, "active", False)  # computed for the cloud, not returned

    cfg = options.pointcloud
    if cfg is None:
        return
    builder = PointCloudBuilder(env.sim.model._model, cfg)

    @sensor(modality="image")  # "image": robosuite does not concatenate it into a -state key
    def pointcloud(obs_cache: dict[str, Any]) -> np.ndarray:
        depths, images = {}, {}
        for camera in cfg.cameras:
            depth = image = None
            if camera in render_depth:  # rendered this step by the camera's own observables
                # (observables update in order, and this one was added last)
                depth = env._observables[camera + DEPTH_SUFFIX]._current_observed_value
                image = env._observables[camera + IMAGE_SUFFIX]._current_observed_value
            if depth is None or image is None:  # not a camera observable, or not sampled yet
                h, w = options.size(camera)
                rgb, raw = env.sim.render(camera_name=camera, width=w, height=h, depth=True)
                depth, image = metres(raw[::-1]), rgb[::-1]
            depths[camera], images[camera] = depth, image
        return builder(env.sim.data._data, depths, images)

    env.add_observable(
        Observable(name=POINTCLOUD_KEY, sensor=pointcloud, sampling_rate=env.control_freq)
    )


def make_env(
    task: str = "Lift",
    *,
    horizon: int = 200,
    seed: int | None = None,
    cameras: Sequence[str] = (),
    image_size: ImageSize | Mapping[str, ImageSize] = 84,
    depth: bool | Collection[str] = False,
    pointcloud: PointCloudConfig | int | None = None,
    options: EnvOptions | None = None,
    fast_render: bool = True,
) -> Any:
    """Build a robosuite environment for ``task``: low-dim state, plus the cameras, depth and
    point cloud asked for (``cameras``/``image_size``/``depth``/``pointcloud``, or the same as
    one ``options``; see ``EnvOptions.create``). Without any, no renderer is made.

    ``seed`` seeds model construction (and the stream before the first ``reset``);
    ``None`` means ``DEFAULT_BUILD_SEED`` so the model is the same in every process.
    ``fast_render=False`` keeps MuJoCo's default (slow on CPU) reflection and multisampling.
    """
    spec = _spec(task)
    if options is None:
        options = EnvOptions.create(cameras, image_size, depth, pointcloud)
    elif cameras or depth or pointcloud is not None:
        raise TypeError("pass either options or cameras/image_size/depth/pointcloud")
    pc_cams = options.pointcloud.cameras if options.pointcloud is not None else ()
    unknown = sorted({c for c in (*options.cameras, *pc_cams) if c not in spec.cameras})
    if unknown:
        raise ValueError(
            f"{task} has no camera {', '.join(map(repr, unknown))}; cameras: {', '.join(spec.cameras)}"
        )
    if options.renders:
        reason = gl_unavailable_reason()
        if reason is not None:
            raise RuntimeError(f"cameras and point clouds need offscreen rendering: {reason}")
    kwargs = env_kwargs(task, horizon=horizon, seed=seed, options=options)
    env = robosuite.make(spec.env_name, **kwargs)
    if options.renders:
        if fast_render:
            apply_fast_rendering(env)
        _add_visual_observables(env, options)
    # Remember how it was built, for env_metadata().
    env._xil_task = task
    env._xil_kwargs = kwargs
    env._xil_options = options
    env._xil_fast_render = fast_render
    return env


def seed_env(env: Any, seed: int) -> None:
    """Reseed robosuite's generator in place (see the module docstring)."""
    env.rng.bit_generator.state = np.random.default_rng(seed).bit_generator.state


def reset(env: Any, seed: int) -> dict[str, np.ndarray]:
    """Reset so the initial state is a deterministic function of ``seed``."""
    seed_env(env, seed)
    return dict(env.reset())


def is_success(env: Any) -> bool:
    """robosuite's own task-success check."""
    return bool(env._check_success())


def env_metadata(env: Any) -> dict[str, Any]:
    """robomimic-style ``env_args`` (env_name, type, env_kwargs) plus provenance.

    ``type`` 1 is robomimic's EnvType.ROBOSUITE_TYPE.
    """
    kwargs = copy.deepcopy(getattr(env, "_xil_kwargs", {}))
    task = getattr(env, "_xil_task", type(env).__name__)
    meta = {
        "env_name": task,
        "type": 1,
        "env_kwargs": kwargs,
        "robot": ROBOT,
        "controller": CONTROLLER,
        "control_freq": int(env.control_freq),
        "horizon": int(env.horizon),
        "robosuite_version": robosuite.__version__,
    }
    options: EnvOptions | None = getattr(env, "_xil_options", None)
    if options is not None and options.renders:
        from clients.sim.rendering import gl_backend

        meta["observations"] = options.to_dict()
        meta["rendering"] = {
            "mujoco_gl": gl_backend(),
            "fast": bool(getattr(env, "_xil_fast_render", True)),
            "image_convention": "upright (row 0 at the top)",
            "depth_unit": "metres along the optical axis",
        }
    json.dumps(meta)  # fail here, not in the HDF5 writer, if something is not JSON
    return meta

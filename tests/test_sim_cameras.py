"""Camera RGB, depth and point clouds from robosuite Lift, their recording by ``xil demos`` and
the mapping from a model's declared observations to the environment (``env_options_for``)."""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import pytest

from clients.sim.env import (
    TASKS,
    EnvOptions,
    env_kwargs,
    env_metadata,
    env_options_for,
    make_env,
    reset,
)
from clients.sim.pointcloud import (
    DEFAULT_WORKSPACE,
    PointCloudBuilder,
    PointCloudConfig,
    camera_rays,
    in_box,
    sample_indices,
)
from clients.sim.rendering import gl_unavailable_reason
from training.demos import record_demos

TABLE_Z = 0.8  # Lift's table top
CAMERAS = ("agentview", "robot0_eye_in_hand")
SIZES = {"agentview": (84, 84), "robot0_eye_in_hand": (48, 64)}  # non-square on purpose

_GL_REASON = gl_unavailable_reason()
needs_gl = pytest.mark.skipif(_GL_REASON is not None, reason=_GL_REASON or "")


@pytest.fixture(scope="module")
def cam_env() -> Iterator[Any]:
    if _GL_REASON is not None:
        pytest.skip(_GL_REASON)
    env = make_env(
        "Lift",
        cameras=CAMERAS,
        image_size=SIZES,
        depth=True,
        pointcloud=PointCloudConfig(num_points=512, cameras=("agentview", "sideview")),
    )
    yield env
    env.close()


def _cube_pixel(env: Any, camera: str, point: np.ndarray) -> tuple[np.ndarray, float]:
    """(u, v) in an upright image (u to the right, v down; pixel (r, c) spans [c, c + 1) x
    [r, r + 1)) and the depth along the optical axis of ``point``, by robosuite's own camera
    matrices."""
    from robosuite.utils.camera_utils import get_camera_transform_matrix

    h, w = SIZES.get(camera, (84, 84))
    uvw = get_camera_transform_matrix(env.sim, camera, h, w) @ np.append(point, 1.0)
    return uvw[:2] / uvw[2], float(uvw[2])


# --- images and depth -------------------------------------------------------------------


@needs_gl
def test_images_and_depth_shapes(cam_env: Any) -> None:
    obs = reset(cam_env, 0)
    for camera in CAMERAS:
        h, w = SIZES[camera]
        image, depth = obs[f"{camera}_image"], obs[f"{camera}_depth"]
        assert image.shape == (h, w, 3) and image.dtype == np.uint8, camera
        assert depth.shape == (h, w, 1) and depth.dtype == np.float32, camera
        assert image.std() > 5  # not a blank frame
    assert obs["pointcloud"].shape == (512, 3) and obs["pointcloud"].dtype == np.float32
    # The expected keys and nothing else beyond the low-dim state.
    visual = {k for k, v in obs.items() if np.ndim(v) >= 2}
    assert visual == set(EnvOptions.create(CAMERAS, SIZES, True, 512).observation_keys())


@needs_gl
def test_images_are_upright(cam_env: Any) -> None:
    obs = reset(cam_env, 0)
    image = obs["agentview_image"]
    # robosuite's raw (OpenGL) render is bottom-up; ours is that, flipped.
    raw = cam_env.sim.render(camera_name="agentview", width=84, height=84)
    np.testing.assert_array_equal(image, raw[::-1])
    # Semantically: the red cube is where robosuite's (top-down, OpenCV) projection puts it.
    (u, v), _ = _cube_pixel(cam_env, "agentview", obs["cube_pos"])
    r, g, b = image[int(v), int(u)].astype(int)
    assert r > 2 * g and r > 2 * b and r > 50, image[int(v), int(u)]
    assert v > 84 / 2  # the cube on the table is in the lower half of agentview, not the top
    # The top rows of agentview look over the table at the robot, not at the near table edge:
    # the bottom rows are the white table top close to the camera.
    assert image[-4:].mean() > image[:4].mean() + 40


@needs_gl
def test_depth_in_metres(cam_env: Any) -> None:
    obs = reset(cam_env, 1)
    depth = obs["agentview_depth"][..., 0]
    (u, v), z = _cube_pixel(cam_env, "agentview", obs["cube_pos"])
    # The cube's visible face is a little in front of its centre (half size about 0.02 m).
    assert z - 0.04 < depth[int(v), int(u)] < z + 0.005, (depth[int(v), int(u)], z)
    # Agentview is roughly 1 m from the table: every pixel is between 0.3 and 5 m away.
    assert depth.min() > 0.3 and depth.max() < 5.0
    # The eye-in-hand camera starts about 0.2 m above the fingertips, 0.2 m above the cube.
    wrist = obs["robot0_eye_in_hand_depth"]
    assert 0.02 < wrist.min() < 0.5


@needs_gl
def test_fast_settings_survive_reset(cam_env: Any) -> None:
    import mujoco

    reset(cam_env, 2)
    ctx = cam_env.sim._render_context_offscreen
    assert ctx.scn.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] == 0
    assert cam_env.sim.model.vis.quality.offsamples == 0
    meta = json.loads(json.dumps(env_metadata(cam_env)))
    assert meta["rendering"]["fast"] is True
    assert meta["env_kwargs"]["camera_names"] == list(CAMERAS)
    assert meta["observations"]["pointcloud"]["num_points"] == 512


def test_state_only_env_has_no_renderer() -> None:
    env = make_env("Lift")
    try:
        assert not env.has_offscreen_renderer and env.sim._render_context_offscreen is None
        obs = reset(env, 0)
        assert all(np.ndim(v) <= 1 for v in obs.values())
        assert set(obs) == set(TASKS["Lift"].low_dim_keys)  # the static list is robosuite's
        assert env.sim.model.camera_names == TASKS["Lift"].cameras
        assert "camera_names" not in env_kwargs("Lift")
    finally:
        env.close()


def test_unknown_camera_is_refused_before_building() -> None:
    with pytest.raises(ValueError, match=r"no camera 'wrist'.*agentview"):
        make_env("Lift", cameras=("wrist",))
    with pytest.raises(ValueError, match="not among the cameras"):
        EnvOptions.create(("agentview",), depth=("sideview",))


# --- point clouds -----------------------------------------------------------------------


def _full_cloud(env: Any, obs: dict[str, np.ndarray], cameras: tuple[str, ...]) -> np.ndarray:
    """Every pixel of ``cameras``' depth, back-projected and cropped (no sampling)."""
    builder = PointCloudBuilder(env.sim.model._model, PointCloudConfig(cameras=cameras))
    points = np.concatenate(
        [builder.world_points(env.sim.data._data, c, obs[f"{c}_depth"]) for c in cameras]
    )
    return points[in_box(points, DEFAULT_WORKSPACE)]


@needs_gl
def test_backprojection_matches_robosuite_projection(cam_env: Any) -> None:
    """Our back-projection, projected again with robosuite's camera_utils matrices, lands on
    the pixel it came from: same intrinsics, extrinsics and axis conventions."""
    from robosuite.utils.camera_utils import get_camera_transform_matrix

    obs = reset(cam_env, 0)
    builder = PointCloudBuilder(cam_env.sim.model._model, PointCloudConfig(cameras=CAMERAS))
    for camera in CAMERAS:  # a fixed camera and one that moves with the gripper
        h, w = SIZES[camera]
        points = builder.world_points(cam_env.sim.data._data, camera, obs[f"{camera}_depth"])
        homo = (
            np.c_[points, np.ones(len(points))]
            @ get_camera_transform_matrix(cam_env.sim, camera, h, w).T
        )
        uv = homo[:, :2] / homo[:, 2:3]
        rows, cols = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
        expected = np.stack([cols.ravel() + 0.5, rows.ravel() + 0.5], axis=1)
        np.testing.assert_allclose(uv, expected, atol=1e-3, err_msg=camera)
        # And the depth is the distance along the optical axis.
        np.testing.assert_allclose(homo[:, 2], obs[f"{camera}_depth"].ravel(), rtol=1e-5)


@needs_gl
@pytest.mark.parametrize("seed", [0, 1])
def test_pointcloud_geometry_in_world_frame(cam_env: Any, seed: int) -> None:
    obs = reset(cam_env, seed)
    cloud = obs["pointcloud"]
    cube, eef = obs["cube_pos"], obs["robot0_eef_pos"]
    low, high = (np.asarray(b) for b in DEFAULT_WORKSPACE)
    assert np.all((cloud >= low - 1e-6) & (cloud <= high + 1e-6))
    # Most of the cropped scene is the table top, at the table's height.
    assert np.mean(np.abs(cloud[:, 2] - TABLE_Z) < 0.003) > 0.5

    full = _full_cloud(cam_env, obs, ("agentview",))
    # The cube: the pixel its centre projects to back-projects onto the cube's surface ...
    (u, v), _ = _cube_pixel(cam_env, "agentview", cube)
    builder = PointCloudBuilder(cam_env.sim.model._model, PointCloudConfig())
    pixel_points = builder.world_points(
        cam_env.sim.data._data, "agentview", obs["agentview_depth"]
    ).reshape(84, 84, 3)
    assert np.linalg.norm(pixel_points[int(v), int(u)] - cube) < 0.035
    # ... and the points above the table over the cube's footprint top out at its top face
    # (at reset the cube is dropped from 1 cm above the table: use its centre, not the table).
    over = full[(np.linalg.norm(full[:, :2] - cube[:2], axis=1) < 0.012) & (full[:, 2] > 0.805)]
    assert len(over) > 5
    top = cube[2] + cam_env.cube.size[2]
    assert abs(over[:, 2].max() - top) < 0.004, (over[:, 2].max(), top)
    # The gripper (above the cube at reset) shows up around the end effector.
    assert np.sum(np.linalg.norm(full - eef, axis=1) < 0.06) > 10


@needs_gl
def test_pointcloud_is_deterministic_with_fixed_n(cam_env: Any) -> None:
    obs = reset(cam_env, 3)
    depths = {c: obs[f"{c}_depth"] for c in CAMERAS}
    images = {c: obs[f"{c}_image"] for c in CAMERAS}
    data, model = cam_env.sim.data._data, cam_env.sim.model._model
    for sampling in ("random", "fps"):
        for n in (64, 50_000):  # fewer and more than the cropped points
            cfg = PointCloudConfig(num_points=n, cameras=CAMERAS, rgb=True, sampling=sampling)
            a = PointCloudBuilder(model, cfg)(data, depths, images)
            b = PointCloudBuilder(model, cfg)(data, depths, images)
            assert a.shape == (n, 6) and a.dtype == np.float32
            np.testing.assert_array_equal(a, b)
            # Each point's colour is a pixel of one of the cameras' images, scaled to [0, 1].
            colours = {tuple(px) for image in images.values() for px in image.reshape(-1, 3)}
            scaled = a[:, 3:] * 255
            np.testing.assert_allclose(scaled, np.round(scaled), atol=1e-3)
            assert {tuple(px) for px in np.round(scaled).astype(np.uint8)} <= colours
    other = PointCloudBuilder(model, PointCloudConfig(cameras=CAMERAS, seed=1))(data, depths)
    first = PointCloudBuilder(model, PointCloudConfig(cameras=CAMERAS))(data, depths)
    assert not np.array_equal(other, first)  # the seed picks the sample
    empty = PointCloudConfig(cameras=CAMERAS, workspace=((5, 5, 5), (6, 6, 6)))
    assert not PointCloudBuilder(model, empty)(data, depths).any()  # zeros, same shape


@needs_gl
def test_pointcloud_reuses_an_image_camera_without_returning_its_depth() -> None:
    cloud = PointCloudConfig(num_points=128, cameras=("agentview",))
    env = make_env("Lift", cameras=("agentview",), image_size=40, pointcloud=cloud)
    try:
        obs = reset(env, 0)
        assert {k for k, v in obs.items() if np.ndim(v) >= 2} == {"agentview_image", "pointcloud"}
        # The cloud comes from the image camera's own (40 px) depth render.
        rgb, raw = env.sim.render(camera_name="agentview", width=40, height=40, depth=True)
        np.testing.assert_array_equal(obs["agentview_image"], rgb[::-1])
        extent = env.sim.model.stat.extent
        near, far = (env.sim.model.vis.map.znear * extent, env.sim.model.vis.map.zfar * extent)
        metres = near / (1.0 - raw[::-1].astype(np.float64) * (1.0 - near / far))
        expected = PointCloudBuilder(env.sim.model._model, cloud)(
            env.sim.data._data, {"agentview": metres}
        )
        np.testing.assert_allclose(obs["pointcloud"], expected, atol=1e-5)
        obs, _, _, _ = env.step(np.zeros(7))
        assert obs["pointcloud"].shape == (128, 3)
    finally:
        env.close()


def test_sampling_and_rays() -> None:
    rng = np.random.default_rng(0)
    points = rng.normal(size=(1000, 3))
    for method in ("random", "fps"):
        idx = sample_indices(points, 100, np.random.default_rng(0), method)
        assert idx.shape == (100,) and len(set(idx.tolist())) == 100
    idx = sample_indices(points[:10], 25, np.random.default_rng(0))
    assert idx.shape == (25,) and set(idx.tolist()) == set(range(10))
    # FPS spreads out: its sample's minimum pairwise distance beats a random one's.
    fps = points[sample_indices(points, 50, np.random.default_rng(0), "fps")]
    rnd = points[sample_indices(points, 50, np.random.default_rng(0), "random")]

    def min_dist(p: np.ndarray) -> float:
        d = np.linalg.norm(p[:, None] - p[None], axis=-1)
        return float(d[np.triu_indices(len(p), 1)].min())

    assert min_dist(fps) > min_dist(rnd)
    # Rays: the centre of an even image is on the optical axis (-z), the top row looks up (+y).
    rays = camera_rays(90.0, 4, 4).reshape(4, 4, 3)
    np.testing.assert_allclose(rays[..., 2], -1.0)
    assert np.all(rays[0, :, 1] > 0) and np.all(rays[:, 0, 0] < 0)
    np.testing.assert_allclose(rays[0, 0], [-0.75, 0.75, -1.0])  # fovy 90: f = H/2


# --- env_options_for ----------------------------------------------------------------------


def _spec(name: str, shape: tuple[int, ...], dtype: str = "float32") -> dict[str, Any]:
    return {"name": name, "shape": shape, "dtype": dtype}


def test_env_options_for_maps_declared_observations() -> None:
    from xil.v1 import policy_pb2 as pb

    specs = [
        pb.TensorSpec(name="robot0_eef_pos", dtype="float32", shape=[3]),
        pb.TensorSpec(name="agentview_image", dtype="uint8", shape=[128, 128, 3]),
        pb.TensorSpec(name="robot0_eye_in_hand_image", dtype="uint8", shape=[84, 84, 3]),
        pb.TensorSpec(name="robot0_eye_in_hand_depth", dtype="float32", shape=[84, 84, 1]),
        pb.TensorSpec(name="sideview_depth", dtype="float32", shape=[64, 48, 1]),
        pb.TensorSpec(name="pointcloud", dtype="float32", shape=[256, 6]),
    ]
    opts = env_options_for(specs)
    assert opts.cameras == ("agentview", "robot0_eye_in_hand", "sideview")
    assert opts.image_sizes == ((128, 128), (84, 84), (64, 48))
    assert opts.depth == ("robot0_eye_in_hand", "sideview")
    assert opts.pointcloud is not None and opts.pointcloud.shape == (256, 6)
    assert opts.pointcloud.rgb
    # It produces exactly the declared keys (the sideview image comes with its depth).
    declared = {s.name: (tuple(s.shape), s.dtype) for s in specs[1:]}
    assert {k: v for k, v in opts.observation_specs().items() if k in declared} == declared
    # The rest of the point cloud settings come from the base config.
    base = PointCloudConfig(cameras=("frontview",), sampling="fps")
    opts = env_options_for([_spec("pointcloud", (128, 3))], pointcloud=base)
    assert opts.pointcloud == PointCloudConfig(
        num_points=128, cameras=("frontview",), sampling="fps"
    )
    assert not env_options_for([_spec("cube_pos", (3,))]).renders  # state only: no renderer
    assert EnvOptions.from_dict(json.loads(json.dumps(opts.to_dict()))) == opts


@pytest.mark.parametrize(
    ("spec", "message"),
    [
        (_spec("wrist_rgb", (84, 84, 3), "uint8"), "'wrist_rgb'.*no such observation"),
        (_spec("nocam_image", (84, 84, 3), "uint8"), "'nocam_image'.*agentview"),
        (_spec("agentview_image", (84, 84, 3), "float32"), "expected \\(H, W, 3\\) uint8"),
        (_spec("agentview_depth", (84, 84), "float32"), "expected \\(H, W, 1\\) float32"),
        (_spec("pointcloud", (512, 4)), "\\(N, 3\\) or \\(N, 6\\)"),
    ],
)
def test_env_options_for_refuses_what_the_simulator_lacks(
    spec: dict[str, Any], message: str
) -> None:
    with pytest.raises(ValueError, match=message) as err:
        env_options_for([_spec("cube_pos", (3,)), spec])
    assert "robot0_eef_pos" in str(err.value) and "pointcloud" in str(err.value)


def test_env_options_for_refuses_mismatched_image_and_depth_sizes() -> None:
    specs = [
        _spec("agentview_image", (84, 84, 3), "uint8"),
        _spec("agentview_depth", (128, 128, 1)),
    ]
    with pytest.raises(ValueError, match="one size"):
        env_options_for(specs)


# --- demos --------------------------------------------------------------------------------


@needs_gl
def test_record_demos_with_cameras(tmp_path: Path) -> None:
    out = tmp_path / "lift_cams.hdf5"
    options = EnvOptions.create(
        CAMERAS, image_size=32, depth=True, pointcloud=PointCloudConfig(num_points=64)
    )
    summary = record_demos("Lift", 1, out, seed_start=0, progress=False, options=options)
    assert summary.kept == 1
    state_env = make_env("Lift")
    first = reset(state_env, summary.seeds_kept[0])
    state_env.close()
    with h5py.File(out, "r") as f:
        data = f["data"]
        assert json.loads(data.attrs["cameras"]) == list(CAMERAS)
        assert json.loads(data.attrs["image_size"]) == {c: [32, 32] for c in CAMERAS}
        assert json.loads(data.attrs["depth"]) == list(CAMERAS)
        assert json.loads(data.attrs["pointcloud"])["num_points"] == 64
        env_args = json.loads(data.attrs["env_args"])
        assert env_args["env_kwargs"]["camera_heights"] == [32, 32]
        assert env_args["observations"] == options.to_dict()
        declared = json.loads(data.attrs["observations"])
        obs = data["demo_0/obs"]
        n = int(data["demo_0"].attrs["num_samples"])
        for camera in CAMERAS:
            image = obs[f"{camera}_image"]
            assert image.shape == (n, 32, 32, 3) and image.dtype == np.uint8
            assert image.chunks == (1, 32, 32, 3) and image.compression == "gzip"
            depth = obs[f"{camera}_depth"]
            assert depth.shape == (n, 32, 32, 1) and depth.dtype == np.float32
            assert 0.0 < depth[()].min() < 5.0
        assert obs["pointcloud"].shape == (n, 64, 3) and obs["pointcloud"].chunks == (1, 64, 3)
        for key, spec in declared.items():
            assert obs[key].shape[1:] == tuple(spec["shape"]) and obs[key].dtype == spec["dtype"]
        # The frames change over the episode (the arm moves), and the low-dim state is the
        # same as without cameras: rendering does not change the physics.
        frames = obs["agentview_image"][()]
        assert np.abs(frames[0].astype(int) - frames[-1]).mean() > 1
        for key, value in first.items():
            np.testing.assert_array_equal(obs[key][0], value, err_msg=key)

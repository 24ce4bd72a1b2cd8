"""Real-time chunking in the server (docs/rtc.md): the soft mask against its formula, guided
inpainting against the paper's algorithm and against exact Gaussian conditioning, frozen
prefixes through the real gRPC server for every sampling head (torch: guided and hard;
onnxruntime: hard), rows without a prefix inside an RTC batch, refusals naming the lengths,
and a session that keeps its previous chunk."""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Iterator

import grpc
import numpy as np
import pytest
import torch

from clients.client import PolicyClient, PolicyError, RtcPrefix
from tests.conftest import SPEC, observation, tiny_config, write_model
from xil_server.config import RFConfig
from xil_server.export.onnx import export_model
from xil_server.rtc import Inpainting, Prefix, soft_mask
from xil_server.runtime.engine import PolicyEngine, load_engine
from xil_server.samplers import make_plan, request_noise, run_plan
from xil_server.serving.batcher import BATCHED_ATOL, Batcher, Job
from xil_server.serving.config import ServerConfig
from xil_server.serving.metrics import Metrics
from xil_server.serving.server import PolicyServer

CHUNK = 6
HEADS = {
    "rf": {"type": "rf", "max_steps": 16},
    "beso": {"type": "beso", "max_steps": 16},
    # No x0 clip: the reference loop below does not clip either.
    "ddpm": {"type": "ddpm", "train_timesteps": 16, "clip_sample": None},
    "bc": {"type": "bc"},
}
SAMPLING = ("rf", "beso", "ddpm")


@pytest.fixture(scope="module")
def engines(tmp_path_factory: pytest.TempPathFactory) -> dict[str, PolicyEngine]:
    root = tmp_path_factory.mktemp("rtc")
    out = {
        name: load_engine(write_model(root / name, tiny_config(chunk=CHUNK, head=head)))
        for name, head in HEADS.items()
    }
    out["rf-onnx"] = load_engine(export_model(root / "rf", root / "rf-onnx").out)
    return out


@pytest.fixture(scope="module")
def client(engines: dict[str, PolicyEngine]) -> Iterator[PolicyClient]:
    """The real server on loopback, serving every engine."""
    srv = PolicyServer(engines, ServerConfig(port=0)).start()
    with PolicyClient(srv.target) as c:
        yield c
    srv.stop()


def on(client: PolicyClient, model: str) -> PolicyClient:
    """A client of ``model`` on the same server."""
    return PolicyClient(client.target, model=model)


OBS = observation(SPEC, (2,), seed=4)  # (obs_history 2, *frame) per key


# --------------------------------------------------------------------------- the mask


def test_soft_mask_matches_the_formula() -> None:
    # The reference implementation's docstring example (d 2, H - s 6, H 10), linear weights
    # 1 1 4/5 3/5 2/5 1/5 0 0 0 0, then the exponential schedule c (e^c - 1) / (e - 1).
    linear = np.array([1, 1, 4 / 5, 3 / 5, 2 / 5, 1 / 5, 0, 0, 0, 0])
    expected = linear * np.expm1(linear) / (math.e - 1)
    np.testing.assert_allclose(soft_mask(2, 4, 10), expected, atol=1e-15)
    # No soft region (H - s <= d): frozen rows only; s = 0 means H.
    np.testing.assert_array_equal(soft_mask(3, 8, 10), [1, 1, 1, 0, 0, 0, 0, 0, 0, 0])
    np.testing.assert_array_equal(soft_mask(2, 0, 10), soft_mask(2, 10, 10))
    # Past the prefix's rows there is nothing to match.
    np.testing.assert_allclose(soft_mask(2, 4, 10, rows=4), [*expected[:4], 0, 0, 0, 0, 0, 0])


# --------------------------------------------------------------------------- the math


def reference_guided(
    x1_of: Callable[[torch.Tensor, int], torch.Tensor],
    taus: list[float],
    x: torch.Tensor,
    target: torch.Tensor,
    weights: torch.Tensor,
    beta: float = 5.0,
) -> torch.Tensor:
    """The paper's guided Euler loop in flow time (tau: 0 noise -> 1 data), written from its
    reference implementation: v = (x1 - x) / (1 - tau), g = J^T [W (Y - x1)],
    lambda = min(beta, (1 - tau) / tau * (tau^2 + (1 - tau)^2) / (1 - tau)^2),
    x += dtau (v + lambda g); on any tau grid."""
    for k in range(len(taus) - 1):
        tau = taus[k]
        xr = x.detach().requires_grad_(True)
        x1 = x1_of(xr, k)
        v = (x1 - xr) / (1 - tau)
        (g,) = torch.autograd.grad(x1, xr, (target - x1) * weights[:, None])
        c = math.inf if tau == 0 else (1 - tau) / tau
        lam = min(c * (tau**2 + (1 - tau) ** 2) / (1 - tau) ** 2, beta)
        x = (xr + (taus[k + 1] - tau) * (v + lam * g)).detach()
    return x


@pytest.mark.parametrize("head", SAMPLING)
def test_guided_sample_is_the_papers_algorithm(engines: dict[str, PolicyEngine], head: str) -> None:
    """Every plan is an Euler step in the flow parameterization x = s x_flow with
    tau = signal / (signal + noise_std): the reference loop on that tau grid, with the
    head's clean-action estimate as x1, must give our sample (float32 rounding apart)."""
    engine = engines[head]
    obs = {k: v[None] for k, v in OBS.items()}
    steps, delay, horizon = 5, 1, 2
    previous = engine.predict(obs, steps, [np.random.default_rng(0)]).actions[0]
    prefix = Prefix(previous[1:], delay, horizon, "guided")  # 5 rows of a 6-chunk
    ours = engine.sample(obs, steps, [np.random.default_rng(3)], prefixes=[prefix])[0]

    plan = make_plan(engine.config.head, steps)
    assert plan.signal is not None and plan.noise_std is not None
    scale = plan.signal + plan.noise_std
    policy, context = engine.runtime.policy, engine.encode(obs)  # type: ignore[attr-defined]

    def x1_of(x_flow: torch.Tensor, k: int) -> torch.Tensor:
        x = x_flow * float(scale[k])
        level = torch.tensor([plan.noise_level[k]], dtype=torch.float32)
        pred = policy.denoise(context, (plan.input_scale[k] * x)[None].float(), level)[0]
        return plan.x0_from_x[k] * x + plan.x0_from_pred[k] * pred

    target = torch.zeros(CHUNK, 7)
    target[:5] = torch.from_numpy(engine.normalizer.normalize_actions(previous[1:]))
    weights = torch.from_numpy(soft_mask(delay, horizon, CHUNK, rows=5)).float()
    z0 = np.random.default_rng(3).standard_normal((CHUNK, 7), dtype=np.float32)
    x_init = torch.from_numpy(z0 * np.float32(plan.init_scale / scale[0]))
    taus = [*(plan.signal / scale), 1.0]
    reference = reference_guided(x1_of, taus, x_init, target, weights).numpy()
    np.testing.assert_allclose(ours, reference, atol=2e-5, rtol=1e-5)
    plain = engine.sample(obs, steps, [np.random.default_rng(3)])[0]
    assert np.abs(ours - plain).max() > 0.05  # the guidance did something


def test_guided_conditions_unit_gaussian_data_exactly() -> None:
    """For a ~ N(0, 1) per element the optimal flow denoiser is linear,
    x1 = (1 - t) / ((1 - t)^2 + t^2) x, and pseudo-inverse guidance with its uncapped weight
    is exact conditioning: at 5 steps the cap binds only at t = 1, where J = 0, so the
    frozen rows (W = 1) end exactly at the prefix (to float32 rounding)."""
    rows, dim, batch = 10, 2, 64
    target = np.random.default_rng(0).normal(size=(batch, rows, dim)).astype(np.float32)
    guide = np.repeat(soft_mask(3, 4, rows)[None, :, None], batch, 0).astype(np.float32)
    inpaint = Inpainting(target, guide, np.zeros((batch, rows, 1), bool))

    def gain(level: np.ndarray) -> float:
        t = float(level[0])
        return (1 - t) / ((1 - t) ** 2 + t**2)

    def denoise(x: np.ndarray, level: np.ndarray) -> np.ndarray:
        return (1 - gain(level)) / float(level[0]) * x  # v = (x - x1) / t

    def denoise_vjp(x: np.ndarray, level: np.ndarray):  # type: ignore[no-untyped-def]
        return denoise(x, level), lambda u: (1 - gain(level)) / float(level[0]) * u

    noise = request_noise([np.random.default_rng(i) for i in range(batch)], (rows, dim))
    out = run_plan(make_plan(RFConfig(), 5), denoise, noise, batch, None, inpaint, denoise_vjp)
    np.testing.assert_allclose(out[:, :3], target[:, :3], atol=1e-5)
    assert np.abs(out[:, 6:] - target[:, 6:]).mean() > 0.5  # the free rows stay free


# --------------------------------------------------------------------------- the server


def frozen_error(chunk: np.ndarray, prefix: np.ndarray, delay: int) -> float:
    return float(np.abs(chunk[:delay] - prefix[:delay]).mean())


@pytest.mark.parametrize("head", SAMPLING)
@pytest.mark.parametrize("method", ["guided", "hard"])
def test_frozen_prefix_is_kept(client: PolicyClient, head: str, method: str) -> None:
    """Hard: the frozen rows are the prefix after the final overwrite, up to the
    normalize -> unnormalize round trip (float32, 1e-6). Guided is a soft constraint on a
    random-weight network (the math is pinned above): its frozen rows must be at most half
    as far from the prefix as the plain sample of the same seed."""
    steps, delay = 8, 2
    with on(client, head) as c:
        previous = c.predict(OBS, steps=steps, seed=1).actions
        prefix = previous[2:]  # 2 actions executed: 4 rows remain
        rtc = c.predict(OBS, steps=steps, seed=2, prefix=RtcPrefix(prefix, 2, delay, 3, method))
        plain = c.predict(OBS, steps=steps, seed=2).actions
    assert rtc.actions.shape == (CHUNK, 7) and np.isfinite(rtc.actions).all()
    if method == "hard":
        np.testing.assert_allclose(rtc.actions[:delay], prefix[:delay], atol=1e-6)
        assert np.abs(rtc.actions[delay:] - plain[delay:]).max() > 0.05  # conditioned on it
    else:
        assert frozen_error(rtc.actions, prefix, delay) < 0.5 * frozen_error(plain, prefix, delay)


def test_row_without_prefix_in_an_rtc_batch_is_its_plain_sample(
    engines: dict[str, PolicyEngine],
) -> None:
    engine = engines["rf"]
    obs = {k: np.stack([v] * 3) for k, v in OBS.items()}
    previous = engine.predict(obs, 4, [np.random.default_rng(0)] * 3).actions[0]
    prefixes = [None, Prefix(previous[1:], 1, 2, "guided"), Prefix(previous[1:], 1, 2, "hard")]
    rngs = lambda: [np.random.default_rng(s) for s in (5, 6, 7)]  # noqa: E731
    mixed = engine.predict(obs, 4, rngs(), prefixes=prefixes).actions
    plain = engine.predict(obs, 4, rngs()).actions
    np.testing.assert_array_equal(mixed[0], plain[0])  # W = 0: exactly the plain sample
    assert np.abs(mixed[1:] - plain[1:]).max() > 0.05

    # Through the batcher: the jobs' prefixes reach the batch, the plain job gets the same
    # actions as alone (within BATCHED_ATOL), and a seeded RTC job is deterministic.
    batcher = Batcher("rf", engine, Metrics())
    try:
        window = {k: v[:1] for k, v in obs.items()}
        jobs = [Job(window, 4, r, None, prefix=p) for r, p in zip(rngs(), prefixes, strict=True)]
        batcher._run(4, jobs)
        results = [j.future.result(timeout=10).actions for j in jobs]
        alone = engine.predict(window, 4, [np.random.default_rng(5)]).actions[0]
        bound = BATCHED_ATOL * engine.normalizer.actions.scale
        assert (np.abs(results[0] - alone) <= bound).all()
        for i in (1, 2):
            again = engine.predict(window, 4, [np.random.default_rng(5 + i)], None, [prefixes[i]])
            assert (np.abs(results[i] - again.actions[0]) <= bound).all()
        np.testing.assert_allclose(results[2][:1], previous[1:2], atol=1e-6)
    finally:
        batcher.close()


def invalid_message(c: PolicyClient, prefix: RtcPrefix) -> str:
    with pytest.raises(PolicyError) as err:
        c.predict(OBS, prefix=prefix)
    assert err.value.code == grpc.StatusCode.INVALID_ARGUMENT, err.value
    return err.value.message


def test_mismatched_prefix_is_refused_naming_the_lengths(client: PolicyClient) -> None:
    rows4 = np.zeros((4, 7), np.float32)
    with on(client, "rf") as c:
        cases = {
            "3 rows but chunk_length 6 - executed 2 = 4": RtcPrefix(rows4[:3], executed=2),
            "shape [4, 5], expected (rows, action_dim 7)": RtcPrefix(rows4[:, :5]),
            "7 rows, more than the chunk_length 6": RtcPrefix(np.zeros((7, 7), np.float32)),
            "delay 3, horizon 2": RtcPrefix(rows4, delay=3, horizon=2),
            "horizon 7 (0 means chunk_length), chunk_length 6": RtcPrefix(rows4, horizon=7),
            "delay 5 exceeds its 4 rows": RtcPrefix(rows4, delay=5),
            "executed 7 exceeds the chunk_length 6": RtcPrefix(rows4, executed=7),
            "delay -1 is negative": RtcPrefix(rows4, delay=-1),
            "method 'soft' is unknown; use one of: guided, hard": RtcPrefix(rows4, method="soft"),
            "Predict is stateless: set prefix.actions": RtcPrefix(None, executed=2),
            "outside the action bounds [-1, 1]": RtcPrefix(rows4 + 2),
            "contains NaN": RtcPrefix(rows4 * np.nan),
        }
        for expected, prefix in cases.items():
            assert expected in invalid_message(c, prefix)
        assert c.predict(OBS).actions.shape == (CHUNK, 7)  # and the server serves on
    with on(client, "bc") as c:
        assert "head 'bc' does not sample" in invalid_message(c, RtcPrefix(rows4, method="hard"))
    with on(client, "rf-onnx") as c:
        message = invalid_message(c, RtcPrefix(rows4, delay=1))
        assert "not supported by the onnxruntime runtime" in message
        assert message.endswith("this model supports: hard")


def test_policy_info_says_which_methods_each_model_serves(client: PolicyClient) -> None:
    methods = {}
    for model in ("rf", "ddpm", "bc", "rf-onnx"):
        with on(client, model) as c:
            methods[model] = json.loads(c.info.metadata["rtc.methods"])
    assert methods == {
        "rf": ["guided", "hard"],
        "ddpm": ["guided", "hard"],
        "bc": [],
        "rf-onnx": ["hard"],
    }


def test_onnx_hard_inpainting_matches_torch(client: PolicyClient) -> None:
    with on(client, "rf") as torch_client, on(client, "rf-onnx") as onnx_client:
        previous = torch_client.predict(OBS, seed=1).actions
        prefix = RtcPrefix(previous[1:], executed=1, delay=2, horizon=2, method="hard")
        a = torch_client.predict(OBS, seed=2, prefix=prefix).actions
        b = onnx_client.predict(OBS, seed=2, prefix=prefix).actions
    np.testing.assert_allclose(b[:2], previous[1:3], atol=1e-6)
    np.testing.assert_allclose(a, b, atol=1e-4)  # the export's parity tolerance


def test_session_keeps_its_previous_chunk_until_a_reset(client: PolicyClient) -> None:
    frames = [{k: v[-1] + 0.1 * i for k, v in OBS.items()} for i in range(4)]
    with on(client, "beso") as c, c.session(seed=3) as session:
        first = session.step(frames[0])
        assert first is not None
        hard = RtcPrefix(None, executed=2, delay=2, horizon=3, method="hard")
        second = session.step(frames[1], prefix=hard)
        assert second is not None
        np.testing.assert_allclose(second.actions[:2], first.actions[2:4], atol=1e-6)
        # The session now holds the second chunk, not the first.
        third = session.step(frames[2], prefix=RtcPrefix(None, executed=1, delay=1, method="hard"))
        assert third is not None
        np.testing.assert_allclose(third.actions[:1], second.actions[1:2], atol=1e-6)
        # A frame without a prefix also becomes the previous chunk.
        fourth = session.step(frames[3])
        guided = session.step(frames[0], prefix=RtcPrefix(None, executed=3, delay=1))
        assert fourth is not None and guided is not None and np.isfinite(guided.actions).all()
        session.reset(seed=3)
        with pytest.raises(PolicyError) as err:
            session.step(frames[0], prefix=hard)
        assert err.value.code == grpc.StatusCode.FAILED_PRECONDITION
        assert "no chunk since its reset" in err.value.message
        assert session.step(frames[0]) is not None  # the refusal changed nothing


def test_session_prefix_survives_a_reconnect(client: PolicyClient) -> None:
    """After the stream is reopened the new server session has no previous chunk: the
    client sends its own copy, so an `executed`-only prefix still continues the chunk."""
    frame = {k: v[-1] for k, v in OBS.items()}
    with on(client, "rf") as c, c.session(seed=3) as session:
        first = session.step(frame)
        assert first is not None
        session._broken = True  # as after a timed-out response: the next call reopens
        hard = RtcPrefix(None, executed=3, delay=2, horizon=2, method="hard")
        second = session.step(frame, prefix=hard)
        assert second is not None and session.reconnected == 1
        np.testing.assert_allclose(second.actions[:2], first.actions[3:5], atol=1e-6)


def test_a_seeded_guided_request_is_deterministic(client: PolicyClient) -> None:
    with on(client, "ddpm") as c:
        previous = c.predict(OBS, seed=1).actions
        prefix = RtcPrefix(previous[2:], executed=2, delay=1, horizon=2)
        a, b = (c.predict(OBS, seed=9, prefix=prefix).actions for _ in range(2))
    np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize(("head", "vjps"), [("rf", 4), ("beso", 3), ("ddpm", 4)])
def test_one_vjp_per_step_except_where_negligible(
    engines: dict[str, PolicyEngine], head: str, vjps: int, monkeypatch: pytest.MonkeyPatch
) -> None:
    """One backward pass per step; BESO's last step at sigma_min (network-term coefficient
    1e-5 < VJP_NEGLIGIBLE) skips it. Counted on the real torch runtime."""
    runtime = engines[head].runtime
    calls: list[int] = []
    original = runtime.denoise_vjp  # type: ignore[attr-defined]

    def counted(context, x, level):  # type: ignore[no-untyped-def]
        pred, vjp = original(context, x, level)
        return pred, lambda u: (calls.append(1), vjp(u))[1]

    monkeypatch.setattr(runtime, "denoise_vjp", counted)
    obs = {k: v[None] for k, v in OBS.items()}
    prefix = Prefix(np.zeros((CHUNK, 7), np.float32), 2, 3, "guided")
    engines[head].predict(obs, 4, [np.random.default_rng(0)], prefixes=[prefix])
    assert len(calls) == vjps

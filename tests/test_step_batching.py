"""Step-level (continuous) batching: rows at different steps of different plans share a
denoiser call, and each row still gets what its request gets alone.

Three levels: the flight's arithmetic against :func:`run_plan` (a row-wise numpy denoiser, so
batching must change nothing, bit for bit), the engine with both runtimes (torch and ONNX:
within BATCHED_ATOL of the request alone), and the server with ``batching.mode = "step"``
(a short request that arrives while a long one runs finishes first; a failing row fails
alone; a row whose deadline passes leaves the flight)."""

from __future__ import annotations

import functools
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import grpc
import numpy as np
import pytest

from clients.client import PolicyClient, PolicyError
from tests.conftest import SPEC, observation, tiny_config, write_model
from xil_server.config import BCConfig, BesoConfig, DDPMConfig, HeadConfig, RFConfig
from xil_server.export.onnx import export_model
from xil_server.rtc import Prefix
from xil_server.runtime.engine import PolicyEngine, load_engine
from xil_server.samplers import make_plan, request_noise, run_plan
from xil_server.serving.batcher import BATCHED_ATOL, Batcher, Job
from xil_server.serving.config import ServerConfig, load_server_config
from xil_server.serving.metrics import Metrics
from xil_server.serving.server import PolicyServer
from xil_server.serving.validation import RequestError
from xil_server.stepping import Flight

SHAPE = (4, 3)  # (Ta, Da)
BOUNDS = (np.full(3, -1.0, np.float32), np.full(3, 1.0, np.float32))
# Every head, with noise after steps (ancestral BESO, DDPM eta 1) and an x0 clip (DDPM).
HEADS: dict[str, HeadConfig] = {
    "beso": BesoConfig(max_steps=16),
    "beso_ancestral": BesoConfig(max_steps=16, sampler="euler_ancestral"),
    "ddpm_eta1_clip": DDPMConfig(train_timesteps=50, eta=1.0, clip_sample=1.0),
    "rf": RFConfig(max_steps=16),
    "bc": BCConfig(),
}


def rowwise(context: np.ndarray, x: np.ndarray, level: np.ndarray) -> np.ndarray:
    """A denoiser whose every output row depends only on its own input row."""
    return np.tanh(x * context[:, None, None] + level[:, None, None]).astype(np.float32)


def cat(contexts: Any) -> np.ndarray:
    return np.concatenate(list(contexts))


@pytest.mark.parametrize("name", list(HEADS))
def test_a_flight_row_equals_its_plan_run_alone(name: str) -> None:
    head = HEADS[name]
    counts = [1] if isinstance(head, BCConfig) else [7, 2, 4, 1, 5]
    # Rows board at different times: row k joins after k steps of the flight.
    contexts = np.linspace(0.5, 1.5, len(counts)).astype(np.float32)
    flight: Flight | None = None
    landed: dict[int, np.ndarray] = {}
    for k in range(len(counts) + max(counts)):
        if k < len(counts):
            plan = make_plan(head, counts[k])
            new = Flight.board(
                [plan], [np.random.default_rng(k)], [k], contexts[k : k + 1], SHAPE, cat, BOUNDS
            )
            flight = new if flight is None else flight.join(new)
        if flight is None:
            break
        flight = flight.step(rowwise)
        out, flight = flight.landed()
        landed.update(out)
    assert sorted(landed) == list(range(len(counts)))
    for k, steps in enumerate(counts):
        denoise = functools.partial(rowwise, contexts[k : k + 1])
        noise = request_noise([np.random.default_rng(k)], SHAPE)
        alone = run_plan(make_plan(head, steps), denoise, noise, 1, BOUNDS)
        np.testing.assert_array_equal(landed[k], alone[0])


def test_a_flight_mixes_steps_in_one_call() -> None:
    """The point of it: rows at different steps (different levels) in one denoiser call."""
    calls: list[np.ndarray] = []

    def recording(context: np.ndarray, x: np.ndarray, level: np.ndarray) -> np.ndarray:
        calls.append(level.copy())
        return rowwise(context, x, level)

    plans = [make_plan(HEADS["rf"], 4)] * 2
    first = Flight.board(
        plans[:1], [np.random.default_rng(0)], ["a"], np.ones(1, np.float32), SHAPE, cat
    )
    flight = first.step(recording).step(recording)
    second = Flight.board(
        plans[1:], [np.random.default_rng(1)], ["b"], np.ones(1, np.float32), SHAPE, cat
    )
    flight = flight.join(second).step(recording)
    np.testing.assert_allclose(calls[-1], [0.5, 1.0])  # "a" at step 2 (t = 0.5), "b" at step 0


def test_a_failed_step_leaves_the_flight_as_it_was() -> None:
    plan = make_plan(HEADS["beso_ancestral"], 3)
    flight = Flight.board(
        [plan] * 2,
        [np.random.default_rng(s) for s in (0, 1)],
        [0, 1],
        np.ones(2, np.float32),
        SHAPE,
        cat,
    )
    before = flight.x.copy()

    def broken(*_: Any) -> np.ndarray:
        raise RuntimeError("boom")

    with pytest.raises(RuntimeError):
        flight.step(broken)
    np.testing.assert_array_equal(flight.x, before)
    assert [r.step for r in flight.rows] == [0, 0]


# --------------------------------------------------------------------------- engines


@pytest.fixture(scope="module")
def engines(tmp_path_factory: pytest.TempPathFactory) -> dict[str, PolicyEngine]:
    root = tmp_path_factory.mktemp("step_batching")
    model = write_model(
        root / "ddpm", tiny_config(head={"type": "ddpm", "eta": 1.0, "train_timesteps": 20})
    )
    export_model(model, root / "ddpm_onnx")
    return {"torch": load_engine(model), "onnx": load_engine(root / "ddpm_onnx")}


# (runtime, where the flight keeps x): torch tensors through the torch runtime's device loop
# (its default, on any device), numpy on the host (onnxruntime's, and torch's if asked)
FLIGHTS = [("torch", False), ("torch", True), ("onnx", False)]


@pytest.mark.parametrize(("runtime", "on_device"), FLIGHTS, ids=["torch", "torch-device", "onnx"])
def test_engine_flight_matches_each_request_alone(
    engines: dict[str, PolicyEngine], runtime: str, on_device: bool
) -> None:
    engine = engines[runtime]
    windows = [{k: v[None] for k, v in observation(SPEC, (2,), seed=s).items()} for s in range(3)]
    steps = [6, 2, 4]
    flight = engine.board(windows[0], steps[:1], [np.random.default_rng(10)], [0], None, on_device)
    assert isinstance(flight.x, np.ndarray) != on_device  # the storage asked for
    flight = engine.advance(flight)  # request 1 and 2 board after one step of request 0
    later = {k: np.concatenate([w[k] for w in windows[1:]]) for k in windows[0]}
    rngs = [np.random.default_rng(s) for s in (11, 12)]
    flight = flight.join(engine.board(later, steps[1:], rngs, [1, 2], None, on_device))
    landed: dict[int, np.ndarray] = {}
    while flight is not None:
        out, flight = engine.advance(flight).landed()
        landed.update(out)
    bound = BATCHED_ATOL * engine.normalizer.actions.scale
    for k in range(3):
        alone = engine.predict(windows[k], steps[k], [np.random.default_rng(10 + k)]).actions[0]
        got = engine.finish(landed[k][None])[0]
        assert (np.abs(got - alone) <= bound).all(), (k, np.abs(got - alone).max())


# --------------------------------------------------------------------------- server


class SlowDenoise:
    """Wraps the runtime's denoisers (``denoise``, and the device loop's
    ``denoise_on_device``): records each call's levels, holds each call ``hold_s`` (a slow
    model, so requests arrive mid-flight), counts calls at once."""

    NAMES = ("denoise", "denoise_on_device")

    def __init__(self, engine: PolicyEngine, hold_s: float) -> None:
        self.runtime = engine.runtime
        self.real = {n: getattr(self.runtime, n) for n in self.NAMES if hasattr(self.runtime, n)}
        self.hold_s = hold_s
        self.levels: list[np.ndarray] = []
        self.running = 0
        self.most = 0
        self.lock = threading.Lock()

    def wrap(self, real: Callable[..., Any]) -> Callable[..., Any]:
        def call(context: Any, x: Any, level: Any) -> Any:
            with self.lock:
                self.running += 1
                self.most = max(self.most, self.running)
                self.levels.append(np.array(level))
            try:
                time.sleep(self.hold_s)
                return real(context, x, level)
            finally:
                with self.lock:
                    self.running -= 1

        return call

    def __enter__(self) -> SlowDenoise:
        for name, real in self.real.items():
            setattr(self.runtime, name, self.wrap(real))
        return self

    def __exit__(self, *exc: object) -> None:
        for name, real in self.real.items():
            setattr(self.runtime, name, real)


class RowWise:
    """Wraps the runtime's ``encode`` and denoisers so that each row is computed alone (batch
    1) and the rows are joined: the model then gives every row bit for bit what it gives it
    alone, whatever it is batched with, and a test can compare a batched request with its seed
    run alone exactly. Any difference left is the noise the row drew, which is what the
    tests using it check."""

    NAMES = ("encode", "denoise", "denoise_on_device")

    def __init__(self, engine: PolicyEngine) -> None:
        self.runtime = engine.runtime
        self.real = {n: getattr(self.runtime, n) for n in self.NAMES if hasattr(self.runtime, n)}

    def _encode(self, obs: Any) -> Any:
        rows = len(next(iter(obs.values())))
        real = self.real["encode"]
        return self.runtime.join(
            [real({k: v[i : i + 1] for k, v in obs.items()}) for i in range(rows)]
        )

    def _denoiser(self, name: str) -> Callable[..., Any]:
        real = self.real[name]
        # denoise gives numpy arrays on the host; denoise_on_device the runtime's arrays
        join = self.runtime.join if name == "denoise_on_device" else cat

        def call(context: Any, x: Any, level: Any) -> Any:
            return join(
                [real(context[i : i + 1], x[i : i + 1], level[i : i + 1]) for i in range(len(x))]
            )

        return call

    def __enter__(self) -> RowWise:
        self.runtime.encode = self._encode
        for name in self.NAMES[1:]:
            if name in self.real:
                setattr(self.runtime, name, self._denoiser(name))
        return self

    def __exit__(self, *exc: object) -> None:
        for name, real in self.real.items():
            setattr(self.runtime, name, real)


def queue_together(batcher: Batcher, threads: list[threading.Thread]) -> None:
    """Start ``threads`` (each sends one request) while the model is held busy, so all of
    them queue and then run (board) as one batch; wait for them to finish."""
    with batcher._run_lock:
        for t in threads:
            t.start()
        while len(batcher) < len(threads):
            time.sleep(0.002)
    for t in threads:
        t.join()


def step_server(engine: PolicyEngine, **batching: Any) -> PolicyServer:
    config = ServerConfig(port=0, batching={"mode": "step", **batching})
    return PolicyServer({"tiny": engine}, config).start()


def test_server_short_request_joins_a_long_one_and_finishes_first(tiny_model: Path) -> None:
    engine = load_engine(tiny_model)
    server = step_server(engine)
    batcher = server.models["tiny"].batcher
    window = observation(SPEC, (2,))
    done: dict[str, float] = {}
    got: dict[str, np.ndarray] = {}
    try:
        inline = server.metrics.inline.labels("tiny")._value.get()  # type: ignore[attr-defined]
        with PolicyClient(server.target, timeout_s=60) as client, SlowDenoise(engine, 0.05) as slow:

            def call(name: str, steps: int, seed: int) -> None:
                got[name] = client.predict(window, steps=steps, seed=seed).actions
                done[name] = time.monotonic()

            # The long request finds the model idle and nothing queued, so it runs inline
            # (in its RPC thread). The short one, sent while it runs, must board the long
            # one's flight at its next step and leave it after 2 of its 12 steps, not wait
            # for all 12.
            long = threading.Thread(target=call, args=("long", 12, 1))
            long.start()
            while not batcher.busy():
                time.sleep(0.002)
            time.sleep(0.06)  # a step or so into the long plan
            short = threading.Thread(target=call, args=("short", 2, 2))
            short.start()
            for t in (long, short):
                t.join()
        assert server.metrics.inline.labels("tiny")._value.get() == inline + 1  # type: ignore[attr-defined]
        assert slow.most == 1  # never two model calls at once
        assert done["short"] < done["long"]
        mixed = [lv for lv in slow.levels if len(lv) > 1 and len(set(lv.tolist())) > 1]
        assert mixed, "no denoiser call had rows at different steps"
        bound = BATCHED_ATOL * engine.normalizer.actions.scale
        batch = {k: v[None] for k, v in window.items()}
        for name, steps, seed in (("long", 12, 1), ("short", 2, 2)):
            alone = engine.predict(batch, steps, [np.random.default_rng(seed)]).actions[0]
            assert (np.abs(got[name] - alone) <= bound).all(), name
    finally:
        server.stop()


@pytest.fixture(scope="module")
def noisy_model(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A model whose sampler draws fresh noise after every step but the last (ancestral)."""
    head = {"type": "beso", "max_steps": 16, "sampler": "euler_ancestral"}
    return write_model(tmp_path_factory.mktemp("noisy") / "noisy", tiny_config(head=head))


def test_server_a_failing_row_fails_alone(noisy_model: Path) -> None:
    """A step that fails after its rows drew their noise (a device error surfaces at the
    copy back, after the work) is retried row by row: the bad row fails alone, and every
    other row gets exactly the actions its seed gets alone (its generator rewound, not drawn
    twice)."""
    engine = load_engine(noisy_model)
    server = step_server(engine)
    batcher = server.models["tiny"].batcher
    real_advance = engine.advance

    def advance(flight: Flight) -> Flight:
        stepped = real_advance(flight)  # this step's noise is drawn
        if any(row.tag.steps == 5 for row in flight.rows):
            raise RuntimeError("this row's numbers break the model")
        return stepped

    window = observation(SPEC, (2,))
    outcomes: dict[int, Any] = {}
    try:
        engine.advance = advance  # type: ignore[method-assign]
        with PolicyClient(server.target, timeout_s=60) as client, RowWise(engine):

            def call(steps: int) -> None:
                try:
                    outcomes[steps] = client.predict(window, steps=steps, seed=steps).actions
                except PolicyError as err:
                    outcomes[steps] = err

            queue_together(
                batcher, [threading.Thread(target=call, args=(s,)) for s in (3, 5, 6, 4)]
            )
            after = client.predict(window, steps=3, seed=3).actions  # still serving
        err = outcomes[5]
        assert isinstance(err, PolicyError) and err.code == grpc.StatusCode.INTERNAL
        assert "this row's numbers break the model" in err.message
        batch = {k: v[None] for k, v in window.items()}
        for steps in (3, 6, 4):
            alone = engine.predict(batch, steps, [np.random.default_rng(steps)]).actions[0]
            assert isinstance(outcomes[steps], np.ndarray), outcomes[steps]
            np.testing.assert_array_equal(outcomes[steps], alone, err_msg=f"{steps} steps")
        np.testing.assert_array_equal(after, outcomes[3])
    finally:
        engine.advance = real_advance  # type: ignore[method-assign]
        server.stop()


def test_batcher_drops_a_row_whose_deadline_passed(tiny_engine: PolicyEngine) -> None:
    batcher = Batcher("tiny", tiny_engine, Metrics(), mode="step")
    window = {k: v[None] for k, v in observation(SPEC, (2,)).items()}

    def job(steps: int, deadline_s: float | None) -> Job:
        deadline = None if deadline_s is None else time.monotonic() + deadline_s
        return Job(window, steps, np.random.default_rng(steps), deadline)

    try:
        with SlowDenoise(tiny_engine, 0.05):
            batcher._run_lock.acquire()  # hold the model so both queue and board together
            try:
                jobs = [batcher.submit(job(16, 0.3)), batcher.submit(job(12, None))]
            finally:
                batcher._run_lock.release()
            with pytest.raises(RequestError) as err:
                jobs[0].result(timeout=30)
            assert err.value.code == grpc.StatusCode.DEADLINE_EXCEEDED
            assert jobs[1].result(timeout=30).actions.shape == (4, 7)
            # A flight whose every row expires ends; the worker goes on serving.
            with batcher._run_lock:
                lone = batcher.submit(job(16, 0.2))
            with pytest.raises(RequestError):
                lone.result(timeout=30)
            assert batcher.submit(job(2, None)).result(timeout=30).actions.shape == (4, 7)
            assert batcher.restarts == 0
    finally:
        batcher.close()


def test_a_row_whose_caller_is_gone_leaves_the_flight(tiny_engine: PolicyEngine) -> None:
    """A cancelled call's row is dropped at the next step (its remaining steps not run)."""
    batcher = Batcher("tiny", tiny_engine, Metrics(), mode="step")
    window = {k: v[None] for k, v in observation(SPEC, (2,)).items()}
    there = threading.Event()
    there.set()
    try:
        with SlowDenoise(tiny_engine, 0.02) as slow:
            with batcher._run_lock:  # both queue, then board together
                gone = batcher.submit(
                    Job(window, 16, np.random.default_rng(0), None, alive=there.is_set)
                )
                stays = batcher.submit(Job(window, 12, np.random.default_rng(1), None))
            time.sleep(0.1)  # a few steps in
            there.clear()  # the client cancels
            with pytest.raises(RequestError) as err:
                gone.result(timeout=30)
            assert err.value.code == grpc.StatusCode.CANCELLED
            assert stays.result(timeout=30).actions.shape == (4, 7)
        rows = [len(lv) for lv in slow.levels]
        assert len(rows) == 12 and rows[-1] == 1  # the 16-step row left before its end
    finally:
        batcher.close()


def test_prefixed_requests_that_board_together_run_as_one_batch(tiny_engine: PolicyEngine) -> None:
    """Real-time chunking prefixes are not stepped: those boarding together run their whole
    plan as one batch per step count (not one by one), beside the flight's plain rows."""
    batcher = Batcher("tiny", tiny_engine, Metrics(), mode="step")
    window = {k: v[None] for k, v in observation(SPEC, (2,)).items()}
    previous = tiny_engine.predict(window, 4, [np.random.default_rng(0)]).actions[0]
    prefix = Prefix(previous[1:], 1, 2, "hard")
    real = tiny_engine.predict
    sizes: list[int] = []

    def predict(obs: Any, *args: Any, **kwargs: Any) -> Any:
        sizes.append(len(obs["hinge"]))
        return real(obs, *args, **kwargs)

    seeds = (1, 2, 3)
    try:
        tiny_engine.predict = predict  # type: ignore[method-assign]
        with batcher._run_lock:  # the model busy: all queue, then board together
            prefixed = [
                batcher.submit(Job(window, 4, np.random.default_rng(s), None, prefix=prefix))
                for s in seeds
            ]
            plain = batcher.submit(Job(window, 4, np.random.default_rng(9), None))
        results = [f.result(timeout=30).actions for f in prefixed]
        plain.result(timeout=30)
    finally:
        tiny_engine.predict = real  # type: ignore[method-assign]
        batcher.close()
    assert sizes == [3]  # the three prefixed rows: one model call; the plain one flew
    bound = BATCHED_ATOL * tiny_engine.normalizer.actions.scale
    for seed, got in zip(seeds, results, strict=True):
        alone = real(window, 4, [np.random.default_rng(seed)], None, [prefix]).actions[0]
        assert (np.abs(got - alone) <= bound).all()


def test_the_mode_is_a_setting_and_a_wrong_one_is_refused() -> None:
    assert load_server_config(None, {"batching.mode": "step"}).batching.mode == "step"
    with pytest.raises(ValueError, match=r"batching\.mode"):
        load_server_config(None, {"batching.mode": "tokens"})
    with pytest.raises(ValueError, match="expected one of request, step"):
        Batcher("x", None, Metrics(), mode="tokens")  # type: ignore[arg-type]

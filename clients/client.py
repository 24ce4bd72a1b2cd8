"""A small client for ``xil.v1.PolicyService``: check the policy's contract once, then
``predict`` (unary, stateless) or run a :class:`Session` over ``StreamActions``.

Needs grpcio + numpy only.
"""

from __future__ import annotations

import queue
import threading
from collections.abc import Iterator, Mapping
from dataclasses import dataclass

import grpc
import numpy as np

from xil import tensors
from xil.v1 import policy_pb2 as pb
from xil.v1 import policy_pb2_grpc as pb_grpc

MAX_MESSAGE_BYTES = 64 << 20


class PolicyError(RuntimeError):
    """A refusal from the server, with its gRPC status code."""

    def __init__(self, code: grpc.StatusCode, message: str) -> None:
        super().__init__(f"{code.name}: {message}")
        self.code = code
        self.message = message


_CODES = {c.value[0]: c for c in grpc.StatusCode}


@dataclass
class Chunk:
    actions: np.ndarray  # (chunk_length, action_dim) float32
    denoising_steps: int
    inference_ms: float


def _chunk(msg: pb.ActionChunk) -> Chunk:
    return Chunk(tensors.decode(msg.actions, "actions"), msg.denoising_steps, msg.inference_ms)


def _options(steps: int | None, seed: int | None, model: str) -> pb.RequestOptions:
    opts = pb.RequestOptions(model=model)
    if steps is not None:
        opts.denoising_steps = steps
    if seed is not None:
        opts.seed = seed
    return opts


class PolicyClient:
    def __init__(self, target: str, model: str = "", timeout_s: float = 30.0) -> None:
        self.target = target
        self.model = model
        self.timeout_s = timeout_s
        self.channel = grpc.insecure_channel(
            target,
            options=[
                ("grpc.max_receive_message_length", MAX_MESSAGE_BYTES),
                ("grpc.max_send_message_length", MAX_MESSAGE_BYTES),
            ],
        )
        self.stub = pb_grpc.PolicyServiceStub(self.channel)
        self._info: pb.PolicyInfo | None = None

    def __enter__(self) -> PolicyClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self.channel.close()

    def wait_ready(self, timeout_s: float = 30.0) -> None:
        grpc.channel_ready_future(self.channel).result(timeout=timeout_s)

    @property
    def info(self) -> pb.PolicyInfo:
        if self._info is None:
            self._info = self._call(
                self.stub.GetPolicyInfo, pb.GetPolicyInfoRequest(model=self.model)
            )
        return self._info

    def _call(self, method, request):
        try:
            return method(request, timeout=self.timeout_s)
        except grpc.RpcError as err:
            raise PolicyError(err.code(), err.details() or "") from None

    def prepare(self, obs: Mapping[str, np.ndarray]) -> dict[str, pb.Tensor]:
        """Select the keys the policy declares and cast to its dtypes; a missing key or a
        wrong frame shape is reported here, before anything is sent."""
        out = {}
        for spec in self.info.observations:
            if spec.name not in obs:
                raise KeyError(f"observation {spec.name!r} needed by the policy is missing")
            array = np.asarray(obs[spec.name], dtype=spec.dtype)
            frame = tuple(spec.shape)
            if array.shape[-len(frame) :] != frame if frame else False:
                raise ValueError(
                    f"observation {spec.name!r}: shape {array.shape}, frame {frame} expected"
                )
            out[spec.name] = tensors.encode(array)
        return out

    def predict(
        self,
        obs: Mapping[str, np.ndarray],
        steps: int | None = None,
        seed: int | None = None,
        instruction: str = "",
    ) -> Chunk:
        """Stateless: ``obs[key]`` is (obs_history, *frame), or *frame when the history is 1."""
        request = pb.PredictRequest(
            observations=self.prepare(obs),
            instruction=instruction,
            options=_options(steps, seed, self.model),
        )
        return _chunk(self._call(self.stub.Predict, request).chunk)

    def session(
        self, instruction: str = "", steps: int | None = None, seed: int | None = None
    ) -> Session:
        session = Session(self)
        session.reset(instruction, steps=steps, seed=seed)
        return session


class Session:
    """One robot session over ``StreamActions``: the server keeps the observation history."""

    def __init__(self, client: PolicyClient) -> None:
        self.client = client
        self._requests: queue.Queue[pb.StreamRequest | None] = queue.Queue()
        self._lock = threading.Lock()
        self._responses: Iterator[pb.StreamResponse] = client.stub.StreamActions(
            iter(self._requests.get, None)
        )

    def __enter__(self) -> Session:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _exchange(self, request: pb.StreamRequest) -> pb.StreamResponse:
        with self._lock:  # one request, one response: keep them paired
            self._requests.put(request)
            try:
                response = next(self._responses)
            except grpc.RpcError as err:
                raise PolicyError(err.code(), err.details() or "") from None
        if response.HasField("error"):
            raise PolicyError(
                _CODES.get(response.error.code, grpc.StatusCode.UNKNOWN), response.error.message
            )
        return response

    def reset(
        self, instruction: str = "", steps: int | None = None, seed: int | None = None
    ) -> None:
        opts = _options(steps, seed, self.client.model)
        self._exchange(pb.StreamRequest(reset=pb.Reset(instruction=instruction, options=opts)))

    def step(
        self, frame: Mapping[str, np.ndarray], predict: bool = True, steps: int | None = None
    ) -> Chunk | None:
        """Send one frame (*frame per key); returns the chunk, or None when ``predict`` is False."""
        msg = pb.Frame(observations=self.client.prepare(frame), predict=predict)
        if steps is not None:
            msg.options.denoising_steps = steps
        response = self._exchange(pb.StreamRequest(frame=msg))
        return _chunk(response.chunk) if response.HasField("chunk") else None

    def close(self) -> None:
        self._requests.put(None)

"""What each front door of the server costs against ``xil.v1 Predict``, measured side by side.

Starts ``xil serve`` with the shipped model in a subprocess, then sends the same observation
through every door (:func:`doors`) and through ``Predict``, request by request (the order
alternating each round), so a noisy spell of the machine hits all alike; each door's p50
round trip is divided by Predict's. Every door is first checked to return Predict's actions
for the same observation and seed. A door's client runs here: the Open Inference Protocol is
driven through this project's generated stubs (``xil.inference``), as a KServe/Triton client
sends it (raw_input_contents, batch of one); openpi's websocket door through openpi's own
client (``pip install '.[bench]'``: openpi-client). Prints one JSON line, also written to
results/benchmarks/doors.json.

    python -m benchmarks.doors [--requests 300] [--warmup 20]
"""

from __future__ import annotations

import argparse
import socket
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from functools import partial

import grpc
import numpy as np

from benchmarks.common import percentiles, start_server, stop_server, time_round, write_result
from clients.client import PolicyClient
from xil.inference import open_inference_grpc_pb2 as oip
from xil.inference import open_inference_grpc_pb2_grpc as oip_grpc
from xil_server.runtime.engine import example_observations, load_engine
from xil_server.serving.doors.oip import datatype_of
from xil_server.serving.run import default_model_dir

# One request through a door: the seed in, the actions (H, D) out.
Call = Callable[[int], np.ndarray]


@dataclass(frozen=True)
class Door:
    """One way into the server. ``connect(target, model, frame)`` opens the door's client
    and returns its :data:`Call` for ``frame`` (``Predict``'s layout: (T, *frame), or *frame
    with a history of 1); ``server_args``: what ``xil serve`` needs to open the door."""

    name: str
    connect: Callable[[str, str, Mapping[str, np.ndarray]], Call]
    server_args: tuple[str, ...] = ()


def predict_door(target: str, model: str, frame: Mapping[str, np.ndarray]) -> Call:
    client = PolicyClient(target, model=model)
    return lambda seed: client.predict(frame, seed=seed).actions


def stream_door(target: str, model: str, frame: Mapping[str, np.ndarray]) -> Call:
    """One ``StreamActions`` session, one frame per call (the server keeps the history). Its
    noise comes from the episode's seed and the frame's index, not the call's ``seed``."""
    session = PolicyClient(target, model=model).session(seed=0)

    def call(seed: int) -> np.ndarray:
        chunk = session.step(frame)
        assert chunk is not None
        return chunk.actions

    return call


def oip_door(target: str, model: str, frame: Mapping[str, np.ndarray]) -> Call:
    stub = oip_grpc.GRPCInferenceServiceStub(grpc.insecure_channel(target))

    def call(seed: int) -> np.ndarray:
        rows = {k: np.ascontiguousarray(v)[None] for k, v in frame.items()}  # batch-first, B=1
        request = oip.ModelInferRequest(
            model_name=model,
            inputs=[
                oip.ModelInferRequest.InferInputTensor(
                    name=k, datatype=datatype_of(v.dtype.name), shape=v.shape
                )
                for k, v in rows.items()
            ],
            raw_input_contents=[v.tobytes() for v in rows.values()],
            parameters={"seed": oip.InferParameter(int64_param=seed)},
        )
        reply = stub.ModelInfer(request, timeout=30)
        shape = tuple(reply.outputs[0].shape)
        return np.frombuffer(reply.raw_output_contents[0], "<f4").reshape(shape)[0]

    return call


def openpi_door(port: int, target: str, model: str, frame: Mapping[str, np.ndarray]) -> Call:
    """openpi's own client (the ``bench`` extra: openpi-client), as openpi's examples use it;
    the door accepts the model's own observation keys beside the mapped openpi names."""
    from openpi_client.websocket_client_policy import WebsocketClientPolicy

    host = target.rsplit(":", 1)[0]
    policy = WebsocketClientPolicy(host, port)  # connects, reads the metadata frame
    return lambda seed: np.asarray(policy.infer({**frame, "seed": seed})["actions"])


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def doors() -> list[Door]:
    """The candidates; openpi's door gets a free port of its own for this run."""
    port = free_port()
    return [
        Door("oip", oip_door),
        Door("openpi", partial(openpi_door, port), ("--openpi-port", str(port))),
    ]


BASELINE = Door("predict", predict_door)


def compare(calls: Mapping[str, Call], requests: int, warmup: int) -> dict[str, object]:
    """Every call against the first one (the baseline), interleaved round by round, who
    goes first alternating: each one's p50/p99 (ms), its p50 over the baseline's, and how
    far its actions are from the baseline's for the same seed."""
    names = list(calls)
    base = names[0]
    reference = calls[base](0)
    result: dict[str, object] = {"requests": requests, "warmup": warmup}
    for name in names[1:]:
        diff = float(np.abs(calls[name](0) - reference).max())
        result[f"{name}_max_abs_diff_vs_{base}"] = diff
    times: dict[str, list[float]] = {}
    for i in range(warmup + requests):
        order = names if i % 2 == 0 else names[::-1]  # who goes first alternates
        into = times if i >= warmup else {}
        time_round({name: partial(calls[name], i) for name in order}, into)
    base_p50 = percentiles(times[base])["p50"]
    for name in names:
        p = percentiles(times[name])
        result[f"{name}_p50_ms"], result[f"{name}_p99_ms"] = p["p50"], p["p99"]
        if name != base:
            result[f"{name}_over_{base}_p50_ratio"] = round(p["p50"] / base_p50, 3)
    return result


def measure(
    target: str,
    model: str,
    frame: Mapping[str, np.ndarray],
    doors: Sequence[Door],
    requests: int,
    warmup: int,
) -> dict[str, object]:
    """Each door against Predict (:func:`compare`), each door's client opened first."""
    calls = {d.name: d.connect(target, model, frame) for d in (BASELINE, *doors)}
    return compare(calls, requests, warmup)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--requests", type=int, default=300, help="per door")
    parser.add_argument("--warmup", type=int, default=20)
    args = parser.parse_args()

    model_dir = default_model_dir()
    engine = load_engine(model_dir, threads=1)
    frame = {k: v[0] for k, v in example_observations(engine.meta, engine.normalizer, 1).items()}
    candidates = doors()
    server_args = [arg for door in candidates for arg in door.server_args]
    proc, target = start_server(["--model", str(model_dir), "--threads", "1", *server_args])
    try:
        with PolicyClient(target) as client:
            client.wait_ready()
            model = client.info.model
        measured = measure(target, model, frame, candidates, args.requests, args.warmup)
        result = {"model": model} | measured
    finally:
        stop_server(proc)
    write_result("doors", result)


if __name__ == "__main__":
    main()

"""What each front door of the server costs against ``xil.v1 Predict``, measured side by side.

Starts ``xil serve`` with the shipped model in a subprocess, then sends the same observation
through every door (:data:`DOORS`) and through ``Predict``, request by request (the order
alternating each round), so a noisy spell of the machine hits all alike; each door's p50
round trip is divided by Predict's. Every door is first checked to return Predict's actions
for the same observation and seed. A door's client runs here: the Open Inference Protocol is
driven through this project's generated stubs (``xil.inference``), as a KServe/Triton client
sends it (raw_input_contents, batch of one). Prints one JSON line, also written to
results/benchmarks/doors.json.

    python -m benchmarks.doors [--requests 300] [--warmup 20]
"""

from __future__ import annotations

import argparse
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from functools import partial

import grpc
import numpy as np

from benchmarks.common import percentiles, start_server, stop_server, time_round, write_result
from clients.client import PolicyClient
from xil.inference import open_inference_grpc_pb2 as oip
from xil.inference import open_inference_grpc_pb2_grpc as oip_grpc
from xil_server.doors.oip import datatype_of
from xil_server.runtime.engine import example_observations, load_engine
from xil_server.serving.server import default_model_dir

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


BASELINE = Door("predict", predict_door)
# The candidates. openpi's websocket door joins once it is on main (its client is the
# `bench` extra's openpi-client): Door("openpi", ..., server_args=("--openpi-port", ...)).
DOORS: list[Door] = [Door("oip", oip_door)]


def measure(
    target: str,
    model: str,
    frame: Mapping[str, np.ndarray],
    doors: Sequence[Door],
    requests: int,
    warmup: int,
) -> dict[str, object]:
    """Each door and Predict, interleaved round by round; their p50/p99 (ms), each door's
    p50 over Predict's, and how far its actions are from Predict's for the same seed."""
    calls = {d.name: d.connect(target, model, frame) for d in (BASELINE, *doors)}
    reference = calls[BASELINE.name](0)
    result: dict[str, object] = {"requests": requests, "warmup": warmup}
    for door in doors:
        diff = float(np.abs(calls[door.name](0) - reference).max())
        result[f"{door.name}_max_abs_diff_vs_predict"] = diff
    times: dict[str, list[float]] = {}
    names = list(calls)
    for i in range(warmup + requests):
        order = names if i % 2 == 0 else names[::-1]  # who goes first alternates
        into = times if i >= warmup else {}
        time_round({name: partial(calls[name], i) for name in order}, into)
    base = percentiles(times[BASELINE.name])
    result[f"{BASELINE.name}_p50_ms"], result[f"{BASELINE.name}_p99_ms"] = base["p50"], base["p99"]
    for door in doors:
        p = percentiles(times[door.name])
        result[f"{door.name}_p50_ms"], result[f"{door.name}_p99_ms"] = p["p50"], p["p99"]
        result[f"{door.name}_over_predict_p50_ratio"] = round(p["p50"] / base["p50"], 3)
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--requests", type=int, default=300, help="per door")
    parser.add_argument("--warmup", type=int, default=20)
    args = parser.parse_args()

    model_dir = default_model_dir()
    engine = load_engine(model_dir, threads=1)
    frame = {k: v[0] for k, v in example_observations(engine.meta, engine.normalizer, 1).items()}
    server_args = [arg for door in DOORS for arg in door.server_args]
    proc, target = start_server(["--model", str(model_dir), "--threads", "1", *server_args])
    try:
        with PolicyClient(target) as client:
            client.wait_ready()
            model = client.info.model
        result = {"model": model} | measure(target, model, frame, DOORS, args.requests, args.warmup)
    finally:
        stop_server(proc)
    result["doors_left_out"] = "openpi: its door (xil serve --openpi-port) is not on main yet"
    write_result("doors", result)


if __name__ == "__main__":
    main()

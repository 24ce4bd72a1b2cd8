"""The onnxruntime runtime: the two exported graphs (and, for a language-conditioned model,
the instruction-embedding graph ``language.onnx``), numpy in and out. Imports no torch."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from xil_server.checkpoint import CheckpointError

ENCODE_FILE = "encode.onnx"
DENOISE_FILE = "denoise.onnx"
LANGUAGE_FILE = "language.onnx"  # token ids (B, ...) -> language embedding (B, D)
# What `xil export` and `xil serve --runtime onnx` export with by default.
DEFAULT_OPSET = 17
DEFAULT_TOLERANCE = 1e-4  # max abs torch/onnxruntime difference


def session_options(threads: int | None):  # -> onnxruntime.SessionOptions
    import onnxruntime as ort

    opts = ort.SessionOptions()
    if threads is not None:
        opts.intra_op_num_threads = threads
    opts.inter_op_num_threads = 1
    # Spinning threads steal the core a simulator or another model needs (docs/platform-notes.md).
    opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    return opts


CUDA_PROVIDER = "CUDAExecutionProvider"


def providers(device: str, available: list[str], source: Path) -> list[Any]:
    """onnxruntime execution providers for ``device`` (cpu, cuda, cuda:N); a GPU device with
    an onnxruntime that lacks the CUDA provider (the CPU wheel) is refused, not run on CPU."""
    if device == "cpu":
        return ["CPUExecutionProvider"]
    kind, _, index = device.partition(":")
    if kind != "cuda" or (index and not index.isdigit()):
        raise CheckpointError(f"{source}: --device {device}: expected cpu, cuda or cuda:N")
    if CUDA_PROVIDER not in available:
        raise CheckpointError(
            f"{source}: --device {device} with the onnx runtime needs onnxruntime's "
            f"{CUDA_PROVIDER} (pip install onnxruntime-gpu instead of onnxruntime); this "
            f"onnxruntime has: {', '.join(available)}"
        )
    # CPU after CUDA: onnxruntime places the few nodes CUDA lacks a kernel for there.
    return [(CUDA_PROVIDER, {"device_id": int(index or 0)}), "CPUExecutionProvider"]


class OnnxRuntime:
    name = "onnxruntime"

    def __init__(self, path: Path, threads: int | None = 1, device: str = "cpu") -> None:
        try:
            import onnxruntime as ort
        except ImportError:
            raise CheckpointError(
                f"{path}: an ONNX model needs onnxruntime (pip install 'xil-server[onnx]')"
            ) from None
        chosen = providers(device, ort.get_available_providers(), Path(path))
        opts = session_options(threads)
        optional = (LANGUAGE_FILE,) if (Path(path) / LANGUAGE_FILE).exists() else ()
        self.sessions = {}
        for file in (ENCODE_FILE, DENOISE_FILE, *optional):
            full = Path(path) / file
            if not full.is_file():
                raise CheckpointError(f"{full}: missing")
            try:
                self.sessions[file] = ort.InferenceSession(str(full), opts, providers=chosen)
            except Exception as err:  # onnxruntime raises its own untyped errors
                raise CheckpointError(f"{full}: not a loadable ONNX graph ({err})") from None
        self.path = Path(path)
        self.encode_inputs = [i.name for i in self.sessions[ENCODE_FILE].get_inputs()]

    def encode(self, obs: Mapping[str, np.ndarray]) -> np.ndarray:
        feeds = {name: np.ascontiguousarray(obs[name]) for name in self.encode_inputs}
        return self.sessions[ENCODE_FILE].run(None, feeds)[0]

    def embed_language(self, ids: np.ndarray) -> np.ndarray:
        session = self.sessions.get(LANGUAGE_FILE)
        if session is None:
            raise CheckpointError(
                f"{self.path / LANGUAGE_FILE}: missing (a language model needs it)"
            )
        return session.run(None, {"ids": ids})[0]

    @staticmethod
    def join(contexts: Sequence[np.ndarray]) -> np.ndarray:
        return np.concatenate(list(contexts))

    def denoise(self, context: np.ndarray, x: np.ndarray, level: np.ndarray) -> np.ndarray:
        feeds = {"context": context, "x": x, "level": level}
        return self.sessions[DENOISE_FILE].run(None, feeds)[0]

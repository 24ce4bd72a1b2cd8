"""The torch runtime: runs a :class:`~xil_server.policy.Policy` on numpy in, numpy out."""

from __future__ import annotations

import logging
from collections.abc import Callable, Mapping, Sequence

import numpy as np
import torch

from xil_server.checkpoint import WEIGHTS_FILE, Checkpoint, CheckpointError
from xil_server.policy import Policy

log = logging.getLogger("xil.serve")


def set_threads(threads: int | None, source: str) -> None:
    """torch's intra-op threads are one process-wide pool (``torch.set_num_threads``): every
    torch model in the process shares the last value set, whatever it was loaded with. So a
    load that changes the count says so, naming the model, instead of silently changing the
    threads of the models already loaded. (ONNX sessions have their own count per model.)"""
    if threads is None:
        return
    current = torch.get_num_threads()
    if current != threads and _loaded[0]:
        log.warning(
            "%s: torch threads are process-wide: %d -> %d for every torch model in this process",
            source, current, threads,
        )  # fmt: skip
    torch.set_num_threads(threads)


_loaded = [False]  # whether a torch model was loaded in this process


def to_tensor(array: np.ndarray, device: torch.device) -> torch.Tensor:
    # Wire arrays are read-only views of the request bytes; torch wants writable memory.
    return torch.from_numpy(np.require(array, requirements=["C", "W"])).to(device)


def load_weights(policy: Policy, weights: Mapping[str, np.ndarray], source: str) -> None:
    """Strict load; a mismatch names the keys instead of torch's generic error."""
    expected = policy.state_dict()
    missing = sorted(set(expected) - set(weights))
    unexpected = sorted(set(weights) - set(expected))
    wrong = [
        f"{k}: {tuple(weights[k].shape)} vs {tuple(expected[k].shape)}"
        for k in expected
        if k in weights and tuple(weights[k].shape) != tuple(expected[k].shape)
    ]
    if missing or unexpected or wrong:
        parts = [
            f"missing {missing[:5]}" if missing else "",
            f"unexpected {unexpected[:5]}" if unexpected else "",
            f"shape mismatch {wrong[:5]}" if wrong else "",
        ]
        raise CheckpointError(
            f"{source}: weights do not match the config: " + "; ".join(p for p in parts if p)
        )
    policy.load_state_dict({k: torch.from_numpy(np.array(v)) for k, v in weights.items()})


# torch.compile modes for the denoiser (``--compile``): "reduce-overhead" records CUDA graphs
# on a GPU (one per batch size), which removes the per-kernel launch cost of a small model.
COMPILE_MODES = ("off", "default", "reduce-overhead", "max-autotune")


def compile_for_inference(
    fn: Callable[..., torch.Tensor], mode: str, device: torch.device
) -> Callable[..., torch.Tensor]:
    """``fn`` (the denoiser) through torch.compile (inductor) in ``mode``, with its own cache
    entries (``isolate_recompiles``: several compiled models in one process do not share one
    recompile limit, past which torch would run them eagerly, with only a warning).

    On CPU with inductor's freezing (docs/backbones.md): parameters are constants of the
    compiled graph, so ops on parameters alone (weights the mixers derive from them) are
    folded at compile time and the linear layers run on prepacked weights: measured 9 %
    faster denoiser calls for the Transformer and xLSTM, 1 % for Mamba. A frozen graph keeps
    the weights of its first call: a served policy's never change. Torch reads the flag
    while it traces, so it is set process-wide (like its thread count); it applies to graphs
    compiled with gradients off only.
    """
    if device.type == "cpu":
        import torch._inductor.config

        torch._inductor.config.freezing = True
    # isolate_recompiles is in torch.compile but not in its typed overloads (torch 2.13).
    return torch.compile(fn, mode=mode, isolate_recompiles=True)  # type: ignore[call-overload]


def check_device(device: str | torch.device, source: str) -> torch.device:
    """The torch device to run on, or a CheckpointError saying why it cannot be used here
    (instead of torch's assertion deep inside the first ``.to``)."""
    dev = torch.device(device)
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise CheckpointError(
                f"{source}: --device {device}: no CUDA device is available to this torch "
                f"({torch.__version__}, torch.cuda.is_available() is False); use --device cpu, "
                "or a CUDA build of torch on a machine with an NVIDIA GPU"
            )
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            raise CheckpointError(
                f"{source}: --device {device}: only {torch.cuda.device_count()} CUDA device(s)"
            )
    elif dev.type not in ("cpu", "meta"):
        raise CheckpointError(f"{source}: --device {device}: expected cpu, cuda or cuda:N")
    return dev


class TorchRuntime:
    """Numpy in, numpy out (``encode``/``denoise``, what every runtime offers), plus a device
    loop: ``denoise_on_device`` takes and returns tensors on the model's device, so the
    engine runs a whole sampling plan there and copies to the host once per request."""

    name = "torch"

    def __init__(
        self, policy: Policy, device: str | torch.device = "cpu", compile: str = "off"
    ) -> None:
        self.device = check_device(device, type(policy).__name__)
        self.policy = policy.to(self.device).eval()
        if compile not in COMPILE_MODES:
            raise ValueError(f"compile={compile!r}: expected one of {', '.join(COMPILE_MODES)}")
        self.compile = compile
        # The guided (vector-Jacobian) path stays eager: it needs the autograd graph.
        self._denoise = (
            policy.denoise
            if compile == "off"
            else compile_for_inference(policy.denoise, compile, self.device)
        )

    @classmethod
    def from_checkpoint(
        cls,
        ckpt: Checkpoint,
        device: str = "cpu",
        threads: int | None = None,
        compile: str = "off",
    ) -> TorchRuntime:
        check_device(device, str(ckpt.path))  # before the weights are read
        set_threads(threads, str(ckpt.path))
        policy = Policy(ckpt.config, ckpt.spec, pretrained=False)  # the checkpoint has them
        load_weights(policy, ckpt.weights, f"{ckpt.path}/{WEIGHTS_FILE}")
        # A served policy is never trained: guided inpainting's backward pass then computes
        # input gradients only (no weight gradients, about half the work).
        policy.requires_grad_(False)
        _loaded[0] = True
        return cls(policy, device, compile)

    # no_grad, not inference_mode: inference tensors cannot be saved for a backward pass, and
    # guided inpainting differentiates the denoiser with this context as a constant.
    @torch.no_grad()
    def encode(self, obs: Mapping[str, np.ndarray]) -> torch.Tensor:
        return self.policy.encode({k: to_tensor(v, self.device) for k, v in obs.items()})

    @torch.inference_mode()
    def embed_language(self, ids: np.ndarray) -> np.ndarray:
        if self.policy.language is None:
            raise ValueError("this policy has no language encoder")
        return self.policy.language.embed(to_tensor(ids, self.device)).float().cpu().numpy()

    @torch.inference_mode()
    def denoise(self, context: torch.Tensor, x: np.ndarray, level: np.ndarray) -> np.ndarray:
        pred = self._run_denoiser(context, to_tensor(x, self.device), to_tensor(level, self.device))
        return pred.float().cpu().numpy()

    def _run_denoiser(
        self, context: torch.Tensor, x: torch.Tensor, level: torch.Tensor
    ) -> torch.Tensor:
        if self.compile != "reduce-overhead":
            return self._denoise(context, x, level)
        # CUDA graphs write every replay's output into the same buffer: each call is its own
        # step, and its prediction is copied out before the next replay overwrites it.
        torch.compiler.cudagraph_mark_step_begin()
        return self._denoise(context, x, level).clone()

    @torch.inference_mode()
    def denoise_on_device(
        self, context: torch.Tensor, x: torch.Tensor, level: torch.Tensor
    ) -> torch.Tensor:
        """x (B, Ta, Da), level (B,) float32 on the model's device -> prediction, there too
        (float32, whatever the policy computes in: the plan's arithmetic is float32)."""
        return self._run_denoiser(context, x, level).float()

    @staticmethod
    def join(contexts: Sequence[torch.Tensor]) -> torch.Tensor:
        return torch.cat(list(contexts))

    def to_device(self, array: np.ndarray) -> torch.Tensor:
        return to_tensor(array, self.device)

    @staticmethod
    def to_host(x: torch.Tensor) -> np.ndarray:
        return x.float().cpu().numpy()

    def denoise_vjp(
        self, context: torch.Tensor, x: np.ndarray, level: np.ndarray
    ) -> tuple[np.ndarray, Callable[[np.ndarray], np.ndarray]]:
        """The prediction and its vector-Jacobian product w.r.t. ``x``: one forward pass that
        records the graph, and one backward pass when the returned function is called (once)."""
        with torch.enable_grad():
            x_t = to_tensor(x, self.device).requires_grad_(True)
            pred = self.policy.denoise(context, x_t, to_tensor(level, self.device))

        def vjp(u: np.ndarray) -> np.ndarray:
            cotangent = to_tensor(u, self.device).to(pred.dtype)
            (grad,) = torch.autograd.grad(pred, x_t, cotangent)
            return grad.float().cpu().numpy()

        return pred.detach().float().cpu().numpy(), vjp

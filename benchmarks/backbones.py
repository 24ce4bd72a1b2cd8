"""Mamba and xLSTM against the Transformer at matched parameters, in torch and onnxruntime.

Three random-weight models of the shipped model's sizes (state observations, dim 128, 4
decoder-only layers, BESO with its 4 default steps, chunk 10): Transformer, Mamba and xLSTM, the
last two with their width knob (``expand``, ``proj_factor``) set by ``match_parameters`` to the
Transformer's mixer size. Each is loaded in torch (1 thread) and exported to ONNX and loaded in
onnxruntime (1 thread, no spinning; torch's OpenMP threads passive too, as in
benchmarks.runtimes), and loaded in torch with the denoiser compiled as ``xil serve --compile
default`` compiles it (``torch_compiled``: inductor, weights frozen; its actions checked equal
to eager's within 1e-5 first). Mamba and xLSTM also run in their reference (training) form, in
torch and exported, for comparison with the inference form. Whole predictions at batch 1 are
timed round by round (one call of every candidate per round, the order reversed every other
round), so a slow spell of the machine hits all of them alike.

The scan alone is also timed in three forms (torch, 1 thread, the matched Mamba's shapes, batch
1 and 16): the reference loop, the inference form's loop (``inference_scan``) and the masked
closed form ``h_t = sum_{s<=t} exp(L_t - L_s) drive_s`` over a lower-triangular (N, N) matrix per
(batch, channel, state), checked equal to the loop before it is timed.

Last, one training step of each backbone (loss, backward, clipped AdamW step, as
training.trainer; batch 128 as the Mamba/xLSTM sweeps, 1 thread), interleaved the same way.

Every call is timed by the wall clock and by this thread's CPU time: the CPU time leaves out
the waits for a core, which on a machine shared with other jobs inflate the wall clock of a
few-millisecond call by a factor that depends on how long it runs.

Ratios: ``<backbone>_<runtime>_ratio`` is its p50 over the Transformer's p50 in the same
runtime (``torch``, ``torch_compiled``, ``onnx``; goal: at most 1.2); ``..._reference_ratio``
the same for the reference form; ``..._cpu_ratio`` the same in CPU time;
``<backbone>_train[_cpu]_ratio`` for the training step. Prints a table and, last, one JSON
line (also written to results/benchmarks/backbones.json).

    python -m benchmarks.backbones [--rounds 150] [--train-rounds 10] [--train-batch 128]
"""

from __future__ import annotations

import os

# Before torch is imported (below, through xil_server): libgomp reads it once, at load.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import argparse
import contextlib
import functools
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch._dynamo

from benchmarks.common import STATE, save_random_model, state_spec, time_round, write_result
from training.trainer import keep_large_buffers
from xil_server.backbones import WIDTH_FIELDS, match_parameters, mixer_parameters
from xil_server.backbones.mamba import Mamba, inference_scan, selective_scan
from xil_server.config import MambaConfig, PolicyConfig, TransformerConfig, XLSTMConfig
from xil_server.export.onnx import export_model
from xil_server.layers import reference_forms
from xil_server.policy import Policy
from xil_server.runtime.engine import PolicyEngine, example_observations, load_engine

DIM = 128
COMPILED = "default"  # the --compile mode of the torch_compiled candidates


def backbones() -> dict[str, Any]:
    """The Transformer and the other two matched to its mixer's parameter count."""
    target = mixer_parameters(TransformerConfig(), DIM)
    return {
        "transformer": TransformerConfig(),
        "mamba": match_parameters(MambaConfig(), DIM, target),
        "xlstm": match_parameters(XLSTMConfig(), DIM, target),
    }


def policy_config(backbone: Any) -> PolicyConfig:
    return PolicyConfig.model_validate(
        {
            "dim": DIM,
            "encoders": [{"type": "state", "keys": list(STATE)}],
            "backbone": backbone.model_dump(),
            "architecture": {"type": "decoder_only", "n_layers": 4},
            "head": {"type": "beso", "default_steps": 4},
        }
    )


def build(out: Path, backbone: Any) -> Path:
    return save_random_model(out, policy_config(backbone), state_spec())


def candidates(tmp: Path) -> dict[str, Callable[[], object]]:
    """name -> one batch-1 prediction; names ``<backbone>_<runtime>[_reference]``."""
    calls: dict[str, Callable[[], object]] = {}
    for name, backbone in backbones().items():
        path = build(tmp / name, backbone)
        forms = [False] if name == "transformer" else [False, True]
        for reference in forms:
            suffix = "_reference" if reference else ""
            form = reference_forms if reference else contextlib.nullcontext
            with form():  # the reference form is the one traced into the graph
                export_model(path, tmp / f"{name}{suffix}-onnx")
            engines = {
                "torch": load_engine(path, threads=1),
                "onnx": load_engine(tmp / f"{name}{suffix}-onnx", threads=1),
            }
            if not reference:
                engines["torch_compiled"] = compiled_engine(path, engines["torch"])
            for runtime, engine in engines.items():
                calls[f"{name}_{runtime}{suffix}"] = functools.partial(predict, engine, form)
    return calls


def compiled_engine(path: Path, eager: PolicyEngine) -> PolicyEngine:
    """The model in torch with its denoiser compiled as ``xil serve --compile default`` does
    (inductor, weights frozen on CPU: torch_runtime.compile_for_inference), compiled by its first
    call, whose actions must equal the eager engine's for the same seed within 1e-5."""
    engine = load_engine(path, threads=1, compile=COMPILED)
    obs = example_observations(eager.meta, eager.normalizer, 1)
    want, got = (e.predict(obs, None, [np.random.default_rng(0)]).actions for e in (eager, engine))
    error = float(np.abs(got - want).max())
    assert error <= 1e-5, f"{path.name}: compiled actions differ from eager by {error:.2e}"
    return engine


def predict(
    engine: PolicyEngine, form: Callable[[], contextlib.AbstractContextManager[None]]
) -> None:
    obs = example_observations(engine.meta, engine.normalizer, 1)
    with form():
        engine.predict(obs, None, [np.random.default_rng(0)])


def closed_form_scan(
    x: torch.Tensor, dt: torch.Tensor, a: torch.Tensor, b: torch.Tensor, c: torch.Tensor
) -> torch.Tensor:
    """The selective scan without a loop: x, dt (B, N, E); a (E, S); b, c (B, N, S) -> y.

    L_t = a * cumsum(dt)_t, so L_t - L_s = a (C_t - C_s): the differences are formed before
    the exponential (never exp(L_t) exp(-L_s), which overflows), and the upper triangle is
    set to +inf first, so exp(a * inf) = 0 with no inf * 0.
    """
    n = x.shape[1]
    cum = torch.cumsum(dt, dim=1)  # (B, N, E)
    diff = cum[:, :, None, :] - cum[:, None, :, :]  # (B, T, S', E): C_t - C_s'
    later = torch.ones(n, n, dtype=torch.bool).triu(1)  # s' > t: no contribution
    diff = diff.masked_fill(later[None, :, :, None], float("inf"))
    weights = torch.exp(diff[..., None] * a)  # (B, T, S', E, S)
    drive = (dt * x)[..., None] * b[:, :, None, :]  # (B, S', E, S)
    states = (weights * drive[:, None]).sum(2)  # (B, T, E, S)
    return (states * c[:, :, None, :]).sum(-1)


def scan_forms(rounds: int) -> dict[str, float]:
    """p50 (us) of the three scan forms at the matched Mamba's inner width, batch 1 and 16."""
    mixer = Mamba(backbones()["mamba"], DIM)
    e, s = mixer.a_log.shape
    a = -torch.exp(mixer.a_log.detach())
    forms = {"reference_loop": selective_scan, "loop": inference_scan, "closed": closed_form_scan}
    result: dict[str, float] = {}
    gen = torch.Generator().manual_seed(0)
    for batch in (1, 16):
        x, dt = torch.randn(batch, 12, e, generator=gen), torch.rand(batch, 12, e, generator=gen)
        b, c = torch.randn(batch, 12, s, generator=gen), torch.randn(batch, 12, s, generator=gen)
        args = (x, dt * 0.2, a, b, c)
        with torch.no_grad():
            want = selective_scan(*args)
            for name, form in forms.items():
                got = form(*args)
                assert (got - want).abs().amax() <= 1e-5 * max(1.0, want.abs().amax().item()), name
            times: dict[str, list[float]] = {}
            calls = {name: functools.partial(form, *args) for name, form in forms.items()}
            for _ in range(rounds if batch == 1 else max(5, rounds // 10)):
                time_round(calls, times)
        for name, t in times.items():
            result[f"scan_{name}_b{batch}_p50_us"] = round(float(np.median(t)) * 1e3, 1)
    return result


def training_steps(batch: int) -> dict[str, Callable[[], object]]:
    """name -> one training step (loss, backward, clipped AdamW step, as training.trainer
    does) of a fresh policy of each backbone, on random normalized data of ``batch`` rows."""
    keep_large_buffers()  # as the trainer: no page faults for the large activations
    rng = np.random.default_rng(0)
    obs = {
        k: torch.from_numpy(rng.normal(size=(batch, 1, d)).astype(np.float32))
        for k, d in STATE.items()
    }
    actions = torch.from_numpy(rng.uniform(-1, 1, (batch, 10, 7)).astype(np.float32))
    calls: dict[str, Callable[[], object]] = {}
    for name, backbone in backbones().items():
        torch.manual_seed(0)
        policy = Policy(policy_config(backbone), state_spec()).train()
        optimizer = torch.optim.AdamW(policy.parameters(), lr=3e-4, weight_decay=0.05)
        calls[name] = functools.partial(train_step, policy, optimizer, obs, actions)
    return calls


def train_step(
    policy: Policy,
    optimizer: torch.optim.Optimizer,
    obs: dict[str, torch.Tensor],
    actions: torch.Tensor,
) -> None:
    loss = policy.loss(obs, actions)
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    torch.nn.utils.clip_grad_norm_(policy.parameters(), 1.0)
    optimizer.step()


def interleaved(
    calls: dict[str, Callable[[], object]], rounds: int
) -> tuple[dict[str, float], dict[str, float]]:
    """p50 wall time and p50 CPU time of this thread (ms) of each call, timed round by round
    (one call of every candidate per round, the order reversed every other round), after one
    warm-up call each. The CPU time leaves out the time the thread waited for a core: on a
    machine shared with other jobs the wall clock of a few-millisecond call mostly measures
    how often it was preempted."""
    for call in calls.values():
        call()
    wall: dict[str, list[float]] = {name: [] for name in calls}
    cpu: dict[str, list[float]] = {name: [] for name in calls}
    flipped = dict(reversed(list(calls.items())))
    for r in range(rounds):
        for name, call in (flipped if r % 2 else calls).items():
            t0, c0 = time.perf_counter(), time.thread_time()
            call()
            cpu[name].append((time.thread_time() - c0) * 1e3)
            wall[name].append((time.perf_counter() - t0) * 1e3)
    return (
        {name: float(np.median(t)) for name, t in wall.items()},
        {name: float(np.median(t)) for name, t in cpu.items()},
    )


def training(rounds: int, batch: int) -> dict[str, float]:
    """p50 training step (ms, wall and CPU) per backbone, interleaved, and each over the
    Transformer's."""
    wall, cpu = interleaved(training_steps(batch), rounds)
    result: dict[str, float] = {"train_batch": batch, "train_rounds": rounds}
    for clock, p50 in (("", wall), ("_cpu", cpu)):
        for name, value in p50.items():
            result[f"{name}_train_step{clock}_p50_ms"] = round(value, 1)
            if name != "transformer":
                result[f"{name}_train{clock}_ratio"] = round(value / p50["transformer"], 3)
    return result


def predictions(rounds: int) -> dict[str, float]:
    """p50 (ms, wall and CPU) of every candidate's batch-1 prediction and its ratio to the
    Transformer in the same runtime: ``<backbone>_<runtime>[_reference][_cpu]_ratio``."""
    with tempfile.TemporaryDirectory() as tmp:
        calls = candidates(Path(tmp))
        # Every compiled candidate was compiled by its check: a compile while timing (a
        # guard that fails per call) would be an error here, not a slow sample.
        with torch._dynamo.config.patch(error_on_recompile=True):
            wall, cpu = interleaved(calls, rounds)
    result: dict[str, float] = {}
    print(
        f"{'candidate':<32}{'p50 ms':>10}{'/ transformer':>15}{'cpu ms':>10}{'/ transformer':>15}"
    )
    for name in wall:
        backbone, _, rest = name.partition("_")
        runtime = "torch_compiled" if rest.startswith("torch_compiled") else rest.split("_")[0]
        base = f"transformer_{runtime}"
        ratios = wall[name] / wall[base], cpu[name] / cpu[base]
        print(
            f"{name:<32}{wall[name]:>10.3f}{ratios[0]:>15.3f}{cpu[name]:>10.3f}{ratios[1]:>15.3f}"
        )
        result[f"{name}_p50_ms"] = round(wall[name], 3)
        result[f"{name}_cpu_p50_ms"] = round(cpu[name], 3)
        if backbone != "transformer":
            result[f"{name}_ratio"] = round(ratios[0], 3)  # backbone_runtime[_reference]
            result[f"{name}_cpu_ratio"] = round(ratios[1], 3)
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--rounds", type=int, default=150, help="calls of each candidate")
    parser.add_argument("--train-rounds", type=int, default=10, help="training steps of each")
    parser.add_argument("--train-batch", type=int, default=128, help="training batch size")
    args = parser.parse_args()

    torch.set_num_threads(1)
    result: dict[str, object] = {"batch": 1, "threads": 1, "dim": DIM, "layers": 4, "steps": 4}
    for name, backbone in backbones().items():
        field = WIDTH_FIELDS.get(type(backbone))
        if field is not None:
            result[f"{name}_{field}"] = getattr(backbone, field)
        result[f"{name}_mixer_parameters"] = mixer_parameters(backbone, DIM)
    result.update(predictions(args.rounds))
    scans = scan_forms(args.rounds)
    for name, value in scans.items():
        print(f"{name:<36}{value:>10.1f} us")
    result.update(scans)
    result["rounds"] = args.rounds
    trained = training(args.train_rounds, args.train_batch)
    for name, value in trained.items():
        print(f"{name:<36}{value:>10}")
    result.update(trained)
    write_result("backbones", result)


if __name__ == "__main__":
    main()

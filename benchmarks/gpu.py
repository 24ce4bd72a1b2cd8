"""The paper's steps table: xLSTM decoder, 1/4/8/12/16 denoising steps, batch 1, on a device.

The model is the paper-sized one of ``benchmarks.runtimes`` (embedding 256, 8 decoder-only
layers, two 128 px cameras through ResNet-18 trunks, plus the Lift state) with the xLSTM
backbone, random weights (latency does not depend on them). Candidates, all loaded from the
same checkpoint on the same device and timed round by round on the same observations (which
goes first alternates, ``benchmarks.runtimes.time_pair``): torch ``eager``, and with
``--compile`` torch.compile's ``default`` mode (``compiled``) and, on CUDA,
``reduce-overhead`` (``graphs``: CUDA graphs). Whole predictions are timed: normalization,
encoder, every denoising step, one copy to the host at the end (docs/gpu.md).

The paper's own figure (an NVIDIA GPU) is printed beside each row as ``paper_ms``, for the
step counts its table has (``--steps`` may ask for others).
Writes results/benchmarks/gpu_<device type>.json (gpu_cuda.json, gpu_cpu.json).

    python -m benchmarks.gpu --device cuda --compile [--seconds 3]
    python -m benchmarks.gpu --device cpu --size tiny --seconds 0   (the CPU smoke run)
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np

from benchmarks.common import paper_sized_model, save_random_model, state_spec, write_result
from benchmarks.runtimes import time_pair
from xil_server.config import PolicyConfig
from xil_server.runtime.engine import PolicyEngine, load_engine

STEPS = (1, 4, 8, 12, 16)
PAPER_MS = {1: 4.9, 4: 14.6, 8: 27.4, 12: 40.4, 16: 53.4}  # the paper's GPU figure
XLSTM = {"type": "xlstm", "n_heads": 4}


def model(out: Path, size: str) -> Path:
    """``paper``: the paper-sized xLSTM decoder; ``tiny``: a state-only one (CPU tests)."""
    if size == "paper":
        return paper_sized_model(out, XLSTM)
    config = PolicyConfig.model_validate(
        {
            "dim": 32,
            "encoders": [{"type": "state", "keys": ["robot0_eef_pos", "cube_pos"]}],
            "backbone": XLSTM,
            "architecture": {"type": "decoder_only", "n_layers": 2},
        }
    )
    return save_random_model(out, config, state_spec())


def candidates(path: Path, device: str, compile: bool, threads: int) -> dict[str, PolicyEngine]:
    modes = {"eager": "off"}
    if compile:
        modes["compiled"] = "default"
        if device.startswith("cuda"):
            modes["graphs"] = "reduce-overhead"
    return {
        name: load_engine(path, device, threads=threads, compile=mode)
        for name, mode in modes.items()
    }


def main(argv: list[str] | None = None) -> dict[str, object]:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--device", default="cuda", help="cuda (default), cuda:N or cpu")
    parser.add_argument("--compile", action="store_true", help="add compiled (and graphs)")
    parser.add_argument("--size", choices=("paper", "tiny"), default="paper")
    parser.add_argument("--seconds", type=float, default=3.0, help="per step count")
    parser.add_argument("--min-runs", type=int, default=10)
    parser.add_argument("--steps", type=int, nargs="+", default=list(STEPS),
                        help="the rows' denoising step counts (default: the paper's)")  # fmt: skip
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    parser.add_argument("--out-dir", type=Path, default=None, help="default results/benchmarks")
    args = parser.parse_args(argv)

    with tempfile.TemporaryDirectory() as tmp:
        engines = candidates(model(Path(tmp) / "xlstm", args.size), args.device, args.compile,
                             args.threads)  # fmt: skip
        any_engine = next(iter(engines.values()))
        result: dict[str, object] = {
            "device": args.device,
            "device_name": device_name(args.device),
            "size": args.size,
            "parameters": any_engine.runtime.policy.num_parameters(),  # type: ignore[attr-defined]
            "batch": 1,
            "threads": args.threads,
            "candidates": list(engines),
        }
        print(f"{'steps':>6}" + "".join(f"{n + ' p50':>16}" for n in engines) + f"{'paper':>10}")
        for steps in args.steps:
            times = time_pair(engines, 1, args.seconds, args.min_runs, steps)
            p50 = {name: float(np.median(t)) for name, t in times.items()}
            for name, value in p50.items():
                result[f"steps_{steps}_{name}_p50_ms"] = round(value, 3)
                if name != "eager":
                    result[f"steps_{steps}_{name}_over_eager_ratio"] = round(
                        value / p50["eager"], 3
                    )
            paper = PAPER_MS.get(steps)
            if paper is not None:
                result[f"steps_{steps}_paper_ms"] = paper
            result[f"steps_{steps}_runs"] = len(times["eager"])
            row = "".join(f"{v:>14.2f}ms" for v in p50.values())
            print(f"{steps:>6}{row}" + (f"{paper:>8.1f}ms" if paper is not None else f"{'-':>10}"))
    write_result(f"gpu_{args.device.split(':')[0]}", result, args.out_dir)
    return result


def device_name(device: str) -> str:
    """The card's name (CUDA) or the processor's, for the record."""
    if device.startswith("cuda"):
        import torch

        return torch.cuda.get_device_name(torch.device(device))
    import platform

    return platform.processor() or platform.machine()


if __name__ == "__main__":
    main()

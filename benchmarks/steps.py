"""Latency against the number of denoising steps, like the paper's inference-time figure.

For DDPM, BESO and RF heads, each with a decoder-only and an encoder-decoder model (random
weights, the shipped model's sizes: state observations, dim 128, 4 layers, chunk 10), measures
whole-prediction p50 latency at 1, 4, 8, 12 and 16 steps, fits the marginal cost of one more
step (least-squares slope), and divides it by the p50 of one denoiser forward. The five step
counts and the forward are timed round by round (one call of each per round), so a slow spell
of the machine hits all of them alike instead of bending the slope. A ratio near 1 means a
step costs one network call and nothing else (goal: at most 1.1); the encoder runs once per
request, so it only shifts the intercept. Both loops are measured: the engine's
(``predict``: an inline or request-mode call) and a flight of one row through step-level
batching (``flight``: xil_server.stepping, what the worker runs in step mode), each against
the same forward. The whole measurement runs ``--repeats`` times (the goal holds in each);
the per-model figures are the last run's. Prints a table and, last, one JSON line (also
written to results/benchmarks/steps.json).

    python -m benchmarks.steps [--runs 30] [--threads 1] [--repeats 3]
"""

from __future__ import annotations

import argparse
import tempfile
from collections.abc import Callable, Mapping
from pathlib import Path

import numpy as np

from benchmarks.common import STATE, save_random_model, state_spec, time_round, write_result
from xil_server.checkpoint import load_checkpoint
from xil_server.config import PolicyConfig
from xil_server.runtime.engine import PolicyEngine, example_observations, load_engine
from xil_server.samplers import make_plan
from xil_server.stepping import Flight

STEPS = (1, 4, 8, 12, 16)
LOOPS = ("predict", "flight")  # the engine's whole-plan loop; step-level batching's flight
HEADS = {"ddpm": {"type": "ddpm"}, "beso": {"type": "beso"}, "rf": {"type": "rf"}}
ARCHITECTURES = {
    "decoder_only": {"type": "decoder_only", "n_layers": 4},
    "encoder_decoder": {"type": "encoder_decoder", "n_encoder_layers": 2, "n_decoder_layers": 4},
}


def build(out: Path, head: Mapping[str, object], architecture: Mapping[str, object]) -> Path:
    config = PolicyConfig.model_validate(
        {
            "dim": 128,
            "encoders": [{"type": "state", "keys": list(STATE)}],
            "architecture": architecture,
            "head": head,
        }
    )
    return save_random_model(out, config, state_spec())


def measure(engine: PolicyEngine, runs: int) -> dict[str, list[float] | float]:
    """p50 ms at each of STEPS of a whole prediction (``predict``: the engine's loop, what an
    inline or request-mode call runs) and of a flight of one row (``flight``: step-level
    batching's loop, boarding to landing), and of one denoiser forward."""
    obs = example_observations(engine.meta, engine.normalizer, 1)

    def predict(steps: int) -> Callable[[], object]:
        return lambda: engine.predict(obs, steps, [np.random.default_rng(0)])

    def flight(steps: int) -> Callable[[], object]:
        def run() -> object:
            rows: Flight | None = engine.board(obs, [steps], [np.random.default_rng(0)], [0])
            landed: list[tuple[object, np.ndarray]] = []
            while rows is not None:
                out, rows = engine.advance(rows).landed()
                landed += out
            return engine.finish(np.stack([x for _, x in landed]))

        return run

    # One denoiser forward, as the sampling loop calls it: context precomputed.
    context = engine.runtime.encode(engine.normalizer.normalize_observations(obs))
    plan = make_plan(engine.config.head, 4)
    x = np.random.default_rng(0).standard_normal((1, engine.config.chunk, 7)).astype(np.float32)
    level = np.full((1,), plan.noise_level[0], dtype=np.float32)
    calls: dict[str, Callable[[], object]] = {f"predict{n}": predict(n) for n in STEPS}
    calls.update({f"flight{n}": flight(n) for n in STEPS})
    calls["forward"] = lambda: engine.runtime.denoise(context, x, level)
    times: dict[str, list[float]] = {}
    time_round(calls, {})  # warm-up
    for _ in range(runs):
        time_round(calls, times)
    p50 = {name: float(np.median(t)) for name, t in times.items()}
    return {
        "predict": [p50[f"predict{n}"] for n in STEPS],
        "flight": [p50[f"flight{n}"] for n in STEPS],
        "forward": p50["forward"],
    }


def one_run(runs: int, threads: int, tmp: Path, result: dict[str, object]) -> float:
    """Every model once; its figures into ``result``; returns the worst ratio of the run."""
    worst = 0.0
    for arch_name, arch in ARCHITECTURES.items():
        for head_name, head in HEADS.items():
            label = f"{head_name}_{arch_name}"
            path = tmp / label
            if not path.exists():
                build(path, head, arch)
                load_checkpoint(path)  # strict: the benchmark models are valid checkpoints
            engine = load_engine(path, threads=threads)
            m = measure(engine, runs)
            forward = float(m["forward"])  # type: ignore[arg-type]
            result[f"{label}_forward_ms"] = round(forward, 3)
            for loop in LOOPS:
                latencies: list[float] = m[loop]  # type: ignore[assignment]
                slope = float(np.polyfit(STEPS, latencies, 1)[0])
                ratio = slope / forward
                worst = max(worst, ratio)
                key = label if loop == "predict" else f"{label}_{loop}"
                result[f"{key}_p50_ms"] = [round(v, 3) for v in latencies]
                result[f"{key}_ms_per_step"] = round(slope, 3)
                result[f"{key}_step_over_forward_ratio"] = round(ratio, 3)
                row = "".join(f"{v:8.2f}" for v in latencies)
                print(f"{label:<22}{loop:<8}{row}  {slope:8.2f} {forward:8.2f} {ratio:7.3f}")
    return worst


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--runs", type=int, default=30, help="timed predictions per point")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--repeats", type=int, default=3, help="independent runs (goal: each)")
    args = parser.parse_args()

    result: dict[str, object] = {
        "threads": args.threads,
        "steps": list(STEPS),
        "repeats": args.repeats,
    }
    header = "".join(f"{n:>8}" for n in STEPS)
    worst: list[float] = []
    with tempfile.TemporaryDirectory() as tmp:
        for repeat in range(args.repeats):
            print(f"run {repeat + 1} of {args.repeats}")
            print(f"{'model':<22}{'loop':<8}{header}   ms/step  forward   ratio")
            worst.append(one_run(args.runs, args.threads, Path(tmp), result))
    # The figures above are the last run's; the goal holds in every run.
    result["max_step_over_forward_ratio_by_run"] = [round(w, 3) for w in worst]
    result["max_step_over_forward_ratio"] = round(max(worst), 3)
    print(f"marginal step cost / one denoiser forward, worst per run: {worst}")
    write_result("steps", result)


if __name__ == "__main__":
    main()

"""One trainer for every policy: AdamW, warmup + cosine LR, EMA, JSONL metrics, periodic and
final checkpoints, exact resume. Hooks see every step, so evaluation or other periodic work
plugs in without a copy of the loop. Over several processes (torchrun, ``xil train --nproc``)
it trains the same model with DDP: see training.distributed.

Output directory::

    train_config.json       the validated config (with overrides applied)
    metrics.jsonl           one JSON object per log step
    checkpoints/step_<N>/   servable checkpoint + trainer_state.* (resumable)
    model/                  the final EMA model, servable (no optimizer state)
"""

from __future__ import annotations

import copy
import hashlib
import json
import math
import subprocess
import time
from collections.abc import Callable
from contextlib import nullcontext
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors.torch import load_file, save_file

from training.config import TrainConfig
from training.dataset import DemoDataset
from training.distributed import Distributed, ShardedNoise, check_distributed, rng_digest
from xil_server.checkpoint import FORMAT_VERSION, CheckpointMeta, save_checkpoint
from xil_server.memory import M_MMAP_THRESHOLD, mallopt
from xil_server.normalization import Normalizer
from xil_server.policy import Policy
from xil_server.runtime.torch_runtime import check_device

STATE_TENSORS = "trainer_state.safetensors"
STATE_JSON = "trainer_state.json"


def keep_large_buffers() -> bool:
    """Let glibc keep freed activation buffers in the heap for the next step.

    By default glibc serves allocations above a few MiB with fresh ``mmap`` and returns them
    on free, so every training step page-faults its large activations in again. The cost is
    that freed memory stays with the process, which a training process wants anyway. A no-op
    (False) off glibc.
    """
    return mallopt((M_MMAP_THRESHOLD, 1 << 30))


class EMA:
    """Exponential moving average of the parameters and buffers, used for serving."""

    def __init__(self, model: torch.nn.Module, decay: float) -> None:
        self.decay = decay
        # Frozen parameters (a CLIP tower) never change: averaging them is wasted work.
        self.frozen = {name for name, p in model.named_parameters() if not p.requires_grad}
        self.model = copy.deepcopy(model).eval().requires_grad_(False)

    @torch.no_grad()
    def update(self, model: torch.nn.Module, step: int) -> None:
        # Warm-up so early steps are not dominated by the random initialisation.
        decay = min(self.decay, (1 + step) / (10 + step))
        for (name, ema_p), p in zip(
            self.model.state_dict().items(), model.state_dict().values(), strict=True
        ):
            if name in self.frozen:
                continue
            if ema_p.dtype.is_floating_point:
                ema_p.lerp_(p, 1 - decay)
            else:
                ema_p.copy_(p)


def lr_at(cfg: TrainConfig, step: int) -> float:
    if step < cfg.warmup_steps:
        return cfg.lr * (step + 1) / cfg.warmup_steps
    progress = (step - cfg.warmup_steps) / max(1, cfg.steps - cfg.warmup_steps)
    cosine = 0.5 * (1 + math.cos(math.pi * min(1.0, progress)))
    return cfg.lr * (cfg.min_lr_ratio + (1 - cfg.min_lr_ratio) * cosine)


def file_sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def git_commit() -> str | None:
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"],
            capture_output=True,
            text=True,
            check=True,
            cwd=Path(__file__).parent,
        )
        return out.stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return None


@dataclass
class TrainState:
    step: int = 0
    history: list[dict[str, float]] = field(default_factory=list)


Hook = Callable[["Trainer", int, dict[str, float]], None]


class ShardedLoss(torch.nn.Module):
    """The policy's training loss as a module's forward, so DDP can wrap it (DDP averages
    gradients of what its forward computed); each rank's noise is its block of the global
    batch's (training.distributed.ShardedNoise)."""

    def __init__(self, policy: Policy, dist: Distributed) -> None:
        super().__init__()
        self.policy, self.dist = policy, dist

    def forward(
        self, obs: dict[str, torch.Tensor], actions: torch.Tensor, texts: list[str] | None
    ) -> torch.Tensor:
        with ShardedNoise(self.dist.rank, self.dist.world, actions.shape[0]):
            return self.policy.loss(obs, actions, texts)


class Trainer:
    def __init__(
        self,
        cfg: TrainConfig,
        out: Path,
        hooks: list[Hook] | None = None,
        command: str | None = None,
        device: str = "cpu",
        dist: Distributed | None = None,
    ) -> None:
        """``command``: how the run was launched, recorded in the checkpoint's provenance.
        ``device``: cpu, cuda or cuda:N; the model, its EMA, the optimizer state and each
        batch live there (checkpoints are written from host copies, so they load anywhere).
        ``dist``: this process's rank in a run of several (``Distributed.from_env()`` under
        torchrun; it joins the process group). Every rank builds the same trainer and calls
        ``fit``; rank 0 alone keeps the EMA, writes the outputs and runs the hooks."""
        self.dist = dist or Distributed()
        check_distributed(cfg.batch_size, cfg.policy.model_dump(), self.dist.world)
        device = self.dist.device(device)
        self.device = check_device(device, str(out))
        self.dist.start(device)
        self.cfg = cfg
        self.out = Path(out)
        self.hooks = hooks or []
        threads = cfg.threads or self.dist.threads()
        if threads:
            torch.set_num_threads(threads)
        keep_large_buffers()
        torch.manual_seed(cfg.seed)
        self.rng = np.random.default_rng(cfg.seed)
        raw = DemoDataset.load(
            Path(cfg.data),
            cfg.policy.observation_keys(),
            cfg.policy.obs_history,
            cfg.policy.chunk,
            max_demos=cfg.max_demos,
        )
        if cfg.instruction is not None:
            raw = raw.with_default_instruction(cfg.instruction)
        self.language = cfg.policy.language()
        if self.language is not None:
            raw.check_instructions(self.language, Path(cfg.data))
        self.spec = raw.spec(cfg.task, cfg.control_rate_hz)
        self.normalizer: Normalizer = raw.fit_normalizer(
            cfg.policy.normalization, cfg.policy.per_channel_keys()
        )
        self.data = raw.normalized(self.normalizer)
        self.policy = Policy(cfg.policy, self.spec).to(self.device)
        self.ema: EMA | None = EMA(self.policy, cfg.ema_decay) if self.dist.is_main else None
        # Every rank seeded alike builds the same initial weights; DDP checks that they match.
        self.ddp: torch.nn.Module | None = None
        if self.dist.world > 1:
            from torch.nn.parallel import DistributedDataParallel

            ids = [self.device.index] if self.device.type == "cuda" else None
            self.ddp = DistributedDataParallel(ShardedLoss(self.policy, self.dist), ids)
        self.optimizer = torch.optim.AdamW(
            self.policy.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay
        )
        self.step = 0
        self.provenance: dict[str, Any] = {
            "data": str(cfg.data),
            "data_sha256": file_sha256(Path(cfg.data)),
            "demos": raw.n_demos,
            "samples": len(raw),
            "command": command or "training.trainer.Trainer (Python API)",
            "seed": cfg.seed,
            "git_commit": git_commit(),
            "parameters": self.policy.num_parameters(),
            "observation_settings": raw.settings,
        }
        if self.dist.world > 1:
            self.provenance["processes"] = self.dist.world

    # ------------------------------------------------------------------ loop

    def loss(self, rows: np.ndarray) -> torch.Tensor:
        """The training loss of dataset rows ``rows`` (B,), computed on the trainer's device
        (over several processes: this rank's block of the global batch, through DDP)."""
        obs_np, act_np = self.data.batch(rows)
        obs = {k: torch.from_numpy(v).to(self.device) for k, v in obs_np.items()}
        actions = torch.from_numpy(act_np).to(self.device)
        texts = list(self.data.instructions[rows]) if self.language is not None else None
        # autocast knows cpu and cuda; any other device (meta, in tests) runs without it.
        autocast = self.device.type if self.device.type in ("cpu", "cuda") else "cpu"
        with torch.autocast(autocast, dtype=torch.bfloat16, enabled=self.cfg.bf16):
            if self.ddp is not None:
                loss: torch.Tensor = self.ddp(obs, actions, texts)
                return loss
            return self.policy.loss(obs, actions, texts)

    def train_step(self) -> dict[str, float]:
        self.policy.train()
        # Every rank draws the whole global batch and keeps its block (training.distributed).
        rows = self.rng.integers(0, len(self.data), self.cfg.batch_size)
        rows = self.dist.shard(rows)
        lr = lr_at(self.cfg, self.step)
        for group in self.optimizer.param_groups:
            group["lr"] = lr
        loss = self.loss(rows)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        grad_norm = torch.nn.utils.clip_grad_norm_(self.policy.parameters(), self.cfg.grad_clip)
        self.optimizer.step()
        if self.ema is not None:
            self.ema.update(self.policy, self.step)
        self.step += 1
        # grad_norm is the global batch's already: DDP left every rank the averaged gradients.
        return {"loss": self.dist.mean(loss), "lr": lr, "grad_norm": grad_norm.item()}

    def fit(self, progress: bool = True) -> Path:
        """Train to ``cfg.steps``; the final model's path. Over several processes every rank
        calls it; rank 0 writes the files and runs the hooks, the others wait at barriers."""
        main = self.dist.is_main
        if main:
            self.out.mkdir(parents=True, exist_ok=True)
            config = self.cfg.model_dump_json(indent=2) + "\n"
            (self.out / "train_config.json").write_text(config)
        bar = _progress(self.cfg.steps, self.step, progress and main)
        window: list[float] = []
        start = time.perf_counter()
        with open(self.out / "metrics.jsonl", "a") if main else nullcontext() as log:
            while self.step < self.cfg.steps:
                metrics = self.train_step()
                window.append(metrics["loss"])
                if bar is not None:
                    bar.update(1)
                if self.step % self.cfg.log_every == 0 or self.step == self.cfg.steps:
                    metrics = {
                        "step": self.step,
                        **metrics,
                        "loss": float(np.mean(window)),
                        "elapsed_s": round(time.perf_counter() - start, 2),
                    }
                    window.clear()
                    if log is not None:
                        log.write(json.dumps(metrics) + "\n")
                        log.flush()
                    if bar is not None:
                        bar.set_postfix(loss=f"{metrics['loss']:.4f}")
                if self.step % self.cfg.checkpoint_every == 0 or self.step == self.cfg.steps:
                    self.save(self.out / "checkpoints" / f"step_{self.step:06d}", resumable=True)
                for hook in self.hooks if main else ():
                    hook(self, self.step, metrics)
        if bar is not None:
            bar.close()
        return self.save(self.out / "model", resumable=False)

    # ------------------------------------------------------------------ checkpoints

    def meta(self) -> CheckpointMeta:
        return CheckpointMeta(
            format_version=FORMAT_VERSION,
            name=self.cfg.name,
            version=f"step-{self.step}",
            policy=self.cfg.policy,
            spec=self.spec,
            provenance={**self.provenance, "steps": self.step},
        )

    def save(self, path: Path, resumable: bool) -> Path:
        """Write a checkpoint (rank 0; over several processes every rank calls it, and the
        others wait at a barrier until it is written)."""
        # Rank 0's generator states resume every rank only if they all hold the same ones.
        self.dist.check_lockstep(rng_digest(self.rng, self.device), self.device)
        if self.ema is not None:
            ema = self.ema.model.state_dict().items()
            weights = {k: v.detach().float().cpu().numpy() for k, v in ema}
            save_checkpoint(path, self.meta(), weights, self.normalizer)
            if resumable:
                self._save_state(path)
        self.dist.barrier()
        return path

    def _save_state(self, path: Path) -> None:
        def host(t: torch.Tensor) -> torch.Tensor:
            return torch.as_tensor(t).detach().cpu().contiguous()

        assert self.ema is not None, "rank 0 saves"
        tensors = {f"policy.{k}": host(v) for k, v in self.policy.state_dict().items()}
        tensors.update({f"ema.{k}": host(v) for k, v in self.ema.model.state_dict().items()})
        opt = self.optimizer.state_dict()
        for index, state in opt["state"].items():
            for name, value in state.items():
                tensors[f"optim.{index}.{name}"] = host(value)
        tensors["torch_rng"] = torch.get_rng_state()
        if self.device.type == "cuda":  # the heads draw their noise on the device
            tensors["cuda_rng"] = torch.cuda.get_rng_state(self.device)
        save_file(tensors, str(path / STATE_TENSORS))
        (path / STATE_JSON).write_text(
            json.dumps(
                {
                    "step": self.step,
                    "param_groups": opt["param_groups"],
                    "numpy_rng": self.rng.bit_generator.state,
                },
                indent=1,
            )
        )

    def resume(self, path: Path) -> None:
        """Continue exactly where a resumable checkpoint stopped (every rank reads it: the
        ranks' weights, optimizer and generator states are equal, so rank 0's serve all)."""
        path = Path(path)
        if not (path / STATE_TENSORS).is_file():
            raise FileNotFoundError(f"{path}: no {STATE_TENSORS}; not a resumable checkpoint")
        tensors = load_file(str(path / STATE_TENSORS))
        state = json.loads((path / STATE_JSON).read_text())
        self.policy.load_state_dict(
            {k[7:]: v for k, v in tensors.items() if k.startswith("policy.")}
        )
        if self.ema is not None:
            self.ema.model.load_state_dict(
                {k[4:]: v for k, v in tensors.items() if k.startswith("ema.")}
            )
        per_param: dict[int, dict[str, torch.Tensor]] = {}
        for key, value in tensors.items():
            if key.startswith("optim."):
                _, index, name = key.split(".", 2)
                per_param.setdefault(int(index), {})[name] = value
        self.optimizer.load_state_dict({"state": per_param, "param_groups": state["param_groups"]})
        torch.set_rng_state(tensors["torch_rng"])
        if self.device.type == "cuda" and "cuda_rng" in tensors:
            torch.cuda.set_rng_state(tensors["cuda_rng"], self.device)
        self.rng.bit_generator.state = state["numpy_rng"]
        self.step = int(state["step"])


def latest_checkpoint(out: Path) -> Path | None:
    found = sorted((Path(out) / "checkpoints").glob("step_*"))
    return found[-1] if found else None


def _progress(total: int, initial: int, enabled: bool):
    if not enabled:
        return None
    try:
        from tqdm import tqdm
    except ImportError:
        return None
    return tqdm(total=total, initial=initial, desc="train", unit="step", dynamic_ncols=True)

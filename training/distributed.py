"""Data-parallel training over several processes (torchrun, DDP): gloo on CPU, nccl on GPU.

One run over N processes trains the same model as one process, up to float summation order:

- ``batch_size`` is the global batch. Every rank draws the same global batch of rows from the
  same seeded generator and computes the loss of its contiguous block of ``batch_size / N``
  rows (``Distributed.shard``); DDP averages the gradients over the ranks, and the mean of N
  equal-sized block means is the mean over the global batch.
- The heads draw their noise (noise levels, Gaussian noise, augmentation offsets) from torch's
  global generator with the batch as the leading dimension. ``ShardedNoise`` makes each such
  draw the global batch's draw and hands the rank its block, so rank r's rows get the noise
  they get in one process.
- So every rank draws the same amounts from the same generators: the generator states stay
  equal across ranks (checked at every checkpoint), and rank 0's saved state resumes all of
  them exactly, with any number of processes.

``launch`` re-runs a command under ``torch.distributed.run`` (what ``torchrun`` is), which sets
RANK, WORLD_SIZE and LOCAL_RANK in each worker; ``Distributed.from_env`` reads them.
"""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
import torch.distributed as torch_dist
from torch.overrides import TorchFunctionMode

# Draws shaped by a size argument, and draws shaped like a tensor argument.
_SIZED: set[Callable[..., Any]] = {torch.rand, torch.randn, torch.randint}
_LIKE: set[Callable[..., Any]] = {torch.rand_like, torch.randn_like, torch.randint_like}


def available_cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


@dataclass(frozen=True)
class Distributed:
    """This process's place in a data-parallel run; the default is a run of one process."""

    rank: int = 0
    world: int = 1
    local_rank: int = 0

    @classmethod
    def from_env(cls) -> Distributed:
        """The rank and world size torchrun gives each worker (a run of one without them)."""
        env = os.environ
        return cls(
            rank=int(env.get("RANK", 0)),
            world=int(env.get("WORLD_SIZE", 1)),
            local_rank=int(env.get("LOCAL_RANK", 0)),
        )

    @property
    def is_main(self) -> bool:
        """Rank 0 keeps the EMA, writes logs and checkpoints, and runs the hooks."""
        return self.rank == 0

    def device(self, device: str) -> str:
        """``cuda`` means this rank's GPU (cuda:LOCAL_RANK) in a run of several processes."""
        return f"cuda:{self.local_rank}" if self.world > 1 and device == "cuda" else device

    def start(self, device: str) -> None:
        """Join the process group: nccl for a CUDA device, gloo otherwise."""
        if self.world == 1 or torch_dist.is_initialized():
            return
        backend = "nccl" if device.startswith("cuda") else "gloo"
        if device.startswith("cuda"):
            torch.cuda.set_device(torch.device(device))
        torch_dist.init_process_group(backend, rank=self.rank, world_size=self.world)

    def stop(self) -> None:
        if self.world > 1 and torch_dist.is_initialized():
            torch_dist.destroy_process_group()

    def threads(self) -> int | None:
        """torch threads per process: the cores shared out (None: torch's default, one process)."""
        return max(1, available_cores() // self.world) if self.world > 1 else None

    def shard(self, rows: np.ndarray) -> np.ndarray:
        """rows (B,) of the global batch -> this rank's contiguous block (B / world,)."""
        if self.world == 1:
            return rows
        per = len(rows) // self.world
        return rows[self.rank * per : (self.rank + 1) * per]

    def barrier(self) -> None:
        if self.world > 1:
            torch_dist.barrier()

    def mean(self, value: torch.Tensor) -> float:
        """The mean of a scalar over the ranks (the global batch's loss from the blocks')."""
        if self.world == 1:
            return float(value.item())
        total = value.detach().float().reshape(1).clone()
        torch_dist.all_reduce(total)
        return float(total.item()) / self.world

    def check_lockstep(self, digest: int, device: torch.device) -> None:
        """Refuse to go on when the ranks' generator states differ: rank 0's checkpoint would
        not resume the others exactly. ``digest``: a number made from this rank's states."""
        if self.world == 1:
            return
        both = torch.tensor([digest, -digest], dtype=torch.int64, device=device)
        torch_dist.all_reduce(both, op=torch_dist.ReduceOp.MAX)
        if int(both[0]) != -int(both[1]):  # max == min: every rank holds the same digest
            raise RuntimeError(
                "the ranks' random generator states differ, so a checkpoint could not resume "
                "them exactly; some randomness in the loss is drawn per rank (see "
                "training.distributed.ShardedNoise)"
            )


def rng_digest(numpy_rng: np.random.Generator, device: torch.device) -> int:
    """A 62-bit digest of the generator states a checkpoint saves (torch, numpy, cuda)."""
    digest = hashlib.sha256(torch.get_rng_state().numpy().tobytes())
    digest.update(json.dumps(numpy_rng.bit_generator.state, sort_keys=True).encode())
    if device.type == "cuda":
        digest.update(torch.cuda.get_rng_state(device).numpy().tobytes())
    return int.from_bytes(digest.digest()[:8], "little") >> 2


class ShardedNoise(TorchFunctionMode):
    """Inside it, a draw from torch's global generator whose leading dimension is a multiple
    k * rows of this rank's batch ``rows`` is drawn at the global batch's size (k * rows *
    world, the draw one process makes) and this rank's block is returned.

    Batch-major draws (B,), (B, Ta, Da), (B * T, 1, 1) thus give rank r exactly the values its
    rows get in one process. A draw of another size (shared by the whole batch) is drawn
    whole, as in one process. Draws from an explicit generator are left alone. Either way every
    rank draws the same amounts, so the generator states stay equal across ranks.
    """

    def __init__(self, rank: int, world: int, rows: int) -> None:
        super().__init__()
        self.rank, self.world, self.rows = rank, world, rows

    def _sharded(self, leading: int) -> bool:
        return self.world > 1 and leading > 0 and leading % self.rows == 0

    def _block(self, out: torch.Tensor, leading: int) -> torch.Tensor:
        return out[self.rank * leading : (self.rank + 1) * leading]

    def __torch_function__(
        self,
        func: Callable[..., Any],
        types: Sequence[type],
        args: Sequence[Any] = (),
        kwargs: dict[str, Any] | None = None,
    ) -> Any:
        kwargs = dict(kwargs or {})
        if kwargs.get("generator") is None:
            if func in _LIKE and args and isinstance(args[0], torch.Tensor):
                like = args[0]
                if like.dim() > 0 and self._sharded(like.shape[0]):
                    n = like.shape[0]
                    big = torch.empty(
                        (n * self.world, *like.shape[1:]), dtype=like.dtype, device=like.device
                    )
                    return self._block(func(big, *args[1:], **kwargs), n)
            elif func in _SIZED:
                size, rest = _split_size(func, list(args), kwargs)
                if size and self._sharded(size[0]):
                    n = size[0]
                    return self._block(func(*rest, (n * self.world, *size[1:]), **kwargs), n)
        return func(*args, **kwargs)


def _split_size(
    func: Callable[..., Any], args: list[Any], kwargs: dict[str, Any]
) -> tuple[tuple[int, ...] | None, list[Any]]:
    """The size of a rand / randn / randint call and its other positional arguments; pops
    ``size`` from ``kwargs``. rand(3), rand(3, 4), rand((3, 4)), randint(10, (3,)),
    randint(0, 10, (3,)), rand(size=(3,))."""
    if "size" in kwargs:
        return tuple(int(s) for s in kwargs.pop("size")), args
    if func is torch.randint:
        if not args or not isinstance(args[-1], (tuple, list, torch.Size)):
            return None, args
        return tuple(int(s) for s in args[-1]), args[:-1]
    if len(args) == 1 and isinstance(args[0], (tuple, list, torch.Size)):
        return tuple(int(s) for s in args[0]), []
    if args and all(isinstance(a, int) for a in args):
        return tuple(args), []
    return None, args


def dropout_fields(raw: Any, at: str = "policy") -> list[str]:
    """The dotted names of every ``dropout`` above 0 in a config dump."""
    found: list[str] = []
    if isinstance(raw, dict):
        for key, value in raw.items():
            name = f"{at}.{key}"
            if key == "dropout" and isinstance(value, (int, float)) and value > 0:
                found.append(name)
            found += dropout_fields(value, name)
    elif isinstance(raw, list):
        for i, value in enumerate(raw):
            found += dropout_fields(value, f"{at}.{i}")
    return found


def check_distributed(batch_size: int, policy: dict[str, Any], world: int) -> None:
    """What a run over ``world`` processes needs of its config, refused before training.

    Dropout masks come from torch's generator inside modules, not as batch-shaped draws
    ShardedNoise can split: every rank would draw the same masks for its rows."""
    if world < 1:
        raise ValueError(f"--nproc {world}: the number of processes must be at least 1")
    if world == 1:
        return
    if batch_size % world:
        raise ValueError(
            f"training in {world} processes: batch_size {batch_size} (the global batch) does "
            f"not split into {world} equal blocks; pass a multiple of {world}, e.g. "
            f"--set batch_size={batch_size // world * world or world}"
        )
    fields = dropout_fields(policy)
    if fields:
        raise ValueError(
            f"training in {world} processes: dropout is not supported (every process would "
            f"draw the same masks); set {', '.join(f + '=0' for f in fields)} or train in one "
            "process"
        )


def launch(nproc: int, module: str, args: list[str], env: dict[str, str] | None = None) -> int:
    """Run ``python -m module *args`` in ``nproc`` processes on this machine through
    torch.distributed.run (torchrun); its exit status. Each worker gets OMP_NUM_THREADS =
    cores / nproc unless it is set (torchrun would set 1)."""
    env = dict(os.environ if env is None else env)
    env.setdefault("OMP_NUM_THREADS", str(max(1, available_cores() // nproc)))
    # "--": torchrun's parser would read the command's own options (--nproc) as its own.
    argv = [sys.executable, "-m", "torch.distributed.run", "--standalone"]
    argv += [f"--nproc_per_node={nproc}", "-m", "--", module, *args]
    return subprocess.call(argv, env=env)


def under_torchrun() -> bool:
    """Whether this process is a torchrun worker (which sets WORLD_SIZE)."""
    return "WORLD_SIZE" in os.environ

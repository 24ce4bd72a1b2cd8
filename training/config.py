"""Training configuration: a policy config plus optimisation settings, one validated file."""

from __future__ import annotations

from typing import Any

from pydantic import Field

from xil_server.config import PolicyConfig, Strict, parse_overrides, set_override


class TrainConfig(Strict):
    name: str = "policy"
    data: str = Field(description="HDF5 demonstrations (robomimic / LIBERO schema)")
    task: str | None = None
    control_rate_hz: float = Field(20.0, gt=0)
    policy: PolicyConfig
    instruction: str | None = Field(
        None,
        description="language-conditioned policies: the instruction of every demo the file "
        "gives none (its own language_instruction attributes win)",
    )
    steps: int = Field(3000, ge=1)
    batch_size: int = Field(256, ge=1)
    lr: float = Field(3e-4, gt=0)
    weight_decay: float = Field(0.05, ge=0)
    warmup_steps: int = Field(100, ge=0)
    min_lr_ratio: float = Field(0.1, ge=0, le=1, description="cosine decays to lr * this")
    grad_clip: float = Field(1.0, gt=0)
    ema_decay: float = Field(0.999, ge=0, lt=1)
    seed: int = 0
    log_every: int = Field(50, ge=1)
    checkpoint_every: int = Field(1000, ge=1)
    bf16: bool = Field(False, description="bfloat16 autocast (faster on CPUs with AVX512-BF16)")
    threads: int | None = Field(None, ge=1)


def load_train_config(raw: dict[str, Any], overrides: list[str]) -> TrainConfig:
    for key, value in parse_overrides(overrides).items():
        set_override(raw, key, value)
    return TrainConfig.model_validate(raw)

"""Training configuration: a policy config plus optimisation settings, one validated file."""

from __future__ import annotations

from typing import Any, Literal

from pydantic import Field, ModelWrapValidatorHandler, model_validator

from xil_server.config import PolicyConfig, Strict, parse_overrides, set_override


class TrainConfig(Strict):
    name: str = "policy"
    data: str = Field(description="HDF5 demonstrations (robomimic / LIBERO schema)")
    task: str | None = None
    control_rate_hz: float = Field(20.0, gt=0)
    policy: PolicyConfig
    match_parameters: Literal["transformer"] | None = Field(
        None,
        description="set a Mamba or xLSTM backbone's width knob (expand / proj_factor) so each "
        "mixer has the Transformer's parameter count at this dim, as the paper compares them; "
        "it replaces the knob's value (a Transformer backbone is left as it is)",
    )
    instruction: str | None = Field(
        None,
        description="language-conditioned policies: the instruction of every demo the file "
        "gives none (its own language_instruction attributes win)",
    )
    max_demos: int | None = Field(
        None, ge=1, description="train on the file's first N demos only (low-data studies)"
    )
    steps: int = Field(3000, ge=1)
    batch_size: int = Field(
        256, ge=1, description="the global batch: in N processes each computes batch_size / N"
    )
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

    @model_validator(mode="wrap")
    @classmethod
    def _match(cls, data: Any, handler: ModelWrapValidatorHandler[TrainConfig]) -> TrainConfig:
        # Here, not in a loader, so that every TrainConfig (file, sweep cell, Python API,
        # a saved train_config.json) holds the width it trains with.
        return matched_parameters(handler(data))


def load_train_config(raw: dict[str, Any], overrides: list[str]) -> TrainConfig:
    for key, value in parse_overrides(overrides).items():
        set_override(raw, key, value)
    return TrainConfig.model_validate(raw)


def matched_parameters(cfg: TrainConfig) -> TrainConfig:
    """``cfg`` with ``match_parameters`` applied to its backbone (idempotent); called by
    TrainConfig's validation."""
    if cfg.match_parameters is None:
        return cfg
    from xil_server.backbones import WIDTH_FIELDS, match_parameters, mixer_parameters
    from xil_server.config import TransformerConfig

    backbone, dim = cfg.policy.backbone, cfg.policy.dim
    if type(backbone) not in WIDTH_FIELDS:
        return cfg
    target = mixer_parameters(TransformerConfig(), dim)
    policy = cfg.policy.model_copy(update={"backbone": match_parameters(backbone, dim, target)})
    return cfg.model_copy(update={"policy": policy})


def match_note(cfg: TrainConfig) -> str:
    """What ``match_parameters`` chose, for the log: "" when it changed nothing."""
    from xil_server.backbones import WIDTH_FIELDS

    field = WIDTH_FIELDS.get(type(cfg.policy.backbone))
    if cfg.match_parameters is None or field is None:
        return ""
    value = getattr(cfg.policy.backbone, field)
    return f" ({cfg.policy.backbone.type} {field} {value}: the {cfg.match_parameters}'s count)"

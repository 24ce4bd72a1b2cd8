"""Validated configuration: one discriminated union per X-IL axis (the ``type`` field).

Adding a member to an axis = one config class here + one builder in that axis' package.
Every model forbids unknown fields, so a typo in a config file is an error naming the field.
"""

from __future__ import annotations

import json
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator


class Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


# --------------------------------------------------------------------------- specs


class ObservationSpec(Strict):
    """One observation key: the shape of ONE frame (no batch or time axis)."""

    name: str
    shape: tuple[int, ...]
    dtype: str = "float32"


class PolicySpec(Strict):
    """What the policy consumes and produces; travels with the checkpoint."""

    observations: tuple[ObservationSpec, ...]
    action_dim: int = Field(gt=0)
    control_rate_hz: float = Field(20.0, gt=0)
    action_low: float = -1.0
    action_high: float = 1.0
    task: str | None = None

    def observation(self, name: str) -> ObservationSpec:
        for obs in self.observations:
            if obs.name == name:
                return obs
        known = ", ".join(o.name for o in self.observations)
        raise KeyError(f"observation {name!r} is not in the spec (known: {known})")


# --------------------------------------------------------------------------- encoders


class StateEncoderConfig(Strict):
    """Low-dim state: the listed keys are concatenated per frame -> MLP -> one token per frame;
    with ``slot_width``, one token per slot per frame instead."""

    type: Literal["state"] = "state"
    keys: tuple[str, ...] = Field(min_length=1)
    hidden_dim: int = Field(256, gt=0)
    n_layers: int = Field(2, ge=1)
    dropout: float = Field(0.0, ge=0.0, lt=1.0)
    slot_width: int | None = Field(
        None,
        gt=0,
        description="the concatenated vector is equal slots of this width (e.g. LIBERO's "
        "object-slots, 8 per object): one MLP shared by the slots plus a learned embedding of "
        "each slot's index, a token per slot, so attention can pick the slot an instruction "
        "names; None: one token for the whole vector",
    )


class ResNetEncoderConfig(Strict):
    """RGB cameras, (H, W, 3) uint8 per frame: ResNet trunk -> one token per camera per frame."""

    type: Literal["resnet"] = "resnet"
    keys: tuple[str, ...] = Field(min_length=1)
    depth: Literal[18, 34] = 18
    # group: min(32, C // 4) groups; group16: C // 16 groups of 16 channels (the reference
    # X-IL code's GroupNorm, for imported runs); batch: BatchNorm2d.
    norm: Literal["group", "batch", "group16"] = "group"
    shared: bool = Field(False, description="one trunk for every camera")
    per_camera_projection: bool = Field(
        False,
        description="one output Linear per camera (the reference X-IL code's), not one "
        "shared by the cameras",
    )
    film: bool = Field(
        False,
        description="FiLM-ResNet: condition each stage on the policy's language encoder",
    )
    crop_pad: int = Field(
        0,
        ge=0,
        description="training only: pad each image by this many pixels (edge values) and "
        "crop it back at a random offset, per image (DrQ-style random shift); 0 is off",
    )


class _PointCloudBase(Strict):
    key: str = "pointcloud"
    # Furthest point sampling down to this many points first (None: use all points).
    n_samples: int | None = Field(None, ge=1)
    use_rgb: bool = Field(False, description="points are (x, y, z, r, g, b), not (x, y, z)")

    @property
    def keys(self) -> tuple[str, ...]:
        return (self.key,)


class DP3EncoderConfig(_PointCloudBase):
    """DP3-style point encoder: per-point MLP (64, 128, 256) + LayerNorm + ReLU, max-pool."""

    type: Literal["dp3"] = "dp3"
    widths: tuple[int, ...] = (64, 128, 256)
    final_norm: bool = Field(
        False,
        description="a LayerNorm after the output Linear (the reference X-IL code's "
        "PointMLPEncoder_Pool with use_final_layer_norm, for imported runs)",
    )


class PointAttentionEncoderConfig(_PointCloudBase):
    """Attention over embedded points with a CLS token (4 layers in X-IL)."""

    type: Literal["point_attention"] = "point_attention"
    n_layers: int = Field(4, ge=1)
    n_heads: int = Field(4, ge=1)
    width: int = Field(128, ge=8)


class _LanguageBase(Strict):
    """A language goal: the request's instruction -> one token. Reads no observation key."""

    @property
    def keys(self) -> tuple[str, ...]:
        return ()


class TaskEmbeddingConfig(_LanguageBase):
    """A learned embedding per known instruction. The table travels in config.json, so a
    served model can say which instructions it knows and refuse any other."""

    type: Literal["task_embedding"] = "task_embedding"
    instructions: tuple[str, ...] = Field(min_length=1)

    @model_validator(mode="after")
    def _check(self) -> TaskEmbeddingConfig:
        repeated = sorted({i for i in self.instructions if self.instructions.count(i) > 1})
        if repeated:
            raise ValueError(f"instructions are listed more than once: {repeated}")
        if "" in self.instructions:
            raise ValueError("an instruction cannot be the empty string (it means 'none sent')")
        return self


# Byte-level tokenizer: id 0 pads, bytes are 1..256, then start- and end-of-text.
BYTE_VOCAB = 259


class ClipTextConfig(_LanguageBase):
    """The CLIP text tower (frozen), then a trained projection to the token width. The
    defaults are ViT-B/32's text tower; smaller sizes exist for tests.

    ``weights``: a local safetensors file with OpenAI CLIP names (``token_embedding.weight``,
    ``positional_embedding``, ``transformer.resblocks.N.*``, ``ln_final.*``,
    ``text_projection``; a full CLIP state_dict works too), read when a policy is first
    built; nothing is ever downloaded. None: random init (tests). ``tokenizer``: a local
    ``tokenizer.json`` (Hugging Face ``tokenizers`` format, e.g. CLIP's); None: a
    deterministic byte-level tokenizer, which real CLIP weights cannot read.
    """

    type: Literal["clip"] = "clip"
    weights: str | None = None
    tokenizer: str | None = None
    width: int = Field(512, gt=0)
    layers: int = Field(12, ge=1)
    heads: int = Field(8, ge=1)
    context: int = Field(77, ge=3, description="token ids per instruction, SOT and EOT included")
    vocab_size: int = Field(49408, gt=0)
    embed_dim: int = Field(512, gt=0, description="text_projection output width")

    @model_validator(mode="after")
    def _check(self) -> ClipTextConfig:
        if self.width % self.heads:
            raise ValueError(f"clip width ({self.width}) must be divisible by heads ({self.heads})")
        if self.weights is not None and self.tokenizer is None:
            raise ValueError(
                "clip weights need CLIP's own tokenizer: pass tokenizer: path/to/tokenizer.json "
                "(the byte-level fallback gives token ids the weights were not trained on)"
            )
        if self.tokenizer is None and self.vocab_size < BYTE_VOCAB:
            raise ValueError(
                f"the byte-level tokenizer needs vocab_size >= {BYTE_VOCAB}, got {self.vocab_size}"
            )
        return self


LanguageConfig = TaskEmbeddingConfig | ClipTextConfig

EncoderConfig = Annotated[
    StateEncoderConfig
    | ResNetEncoderConfig
    | DP3EncoderConfig
    | PointAttentionEncoderConfig
    | TaskEmbeddingConfig
    | ClipTextConfig,
    Field(discriminator="type"),
]

# --------------------------------------------------------------------------- backbones


class TransformerConfig(Strict):
    """Self-attention mixer (the X-Layer) of an X-Block.

    Size: ``4 * dim**2 + 4 * dim`` parameters at any head count; the reference the other
    backbones are matched to (``backbones.match_parameters``).
    """

    type: Literal["transformer"] = "transformer"
    n_heads: int = Field(4, gt=0)
    causal: bool = True
    dropout: float = Field(0.0, ge=0.0, lt=1.0)


class MambaConfig(Strict):
    """Selective state-space mixer (Mamba-1), always causal: a scan runs left to right.

    Size: about ``3 * expand * dim**2`` parameters (in/out projections); at the defaults
    1.6-1.8x the Transformer's (dim 512-128). ``expand`` is the knob for matching parameter
    counts: ``expand`` 1.125-1.25 matches the Transformer (``backbones.match_parameters``).
    """

    type: Literal["mamba"] = "mamba"
    d_state: int = Field(16, gt=0, description="state size per channel")
    d_conv: int = Field(4, ge=1, description="causal depthwise conv width")
    expand: float = Field(2.0, gt=0, description="inner width = expand * dim")
    dt_rank: int | None = Field(None, gt=0, description="None: ceil(dim / 16)")


class XLSTMConfig(Strict):
    """mLSTM mixer (xLSTM's matrix memory, exponential input gate), always causal; parallel
    (quadratic) form, exact for the fixed sequence length of a model.

    Size: about ``3 * proj_factor * dim**2`` parameters (up/down projections); at the defaults
    1.55-1.7x the Transformer's (dim 512-128). ``proj_factor`` is the knob for matching
    parameter counts: about 1.25 matches the Transformer (``backbones.match_parameters``).
    ``n_heads`` split the inner width; the inner width is rounded up to a multiple of
    ``n_heads`` and ``qkv_blocksize``.
    """

    type: Literal["xlstm"] = "xlstm"
    n_heads: int = Field(4, gt=0, description="mLSTM heads over the inner width")
    proj_factor: float = Field(2.0, gt=0, description="inner width = proj_factor * dim")
    d_conv: int = Field(4, ge=1, description="causal depthwise conv width before q and k")
    qkv_blocksize: int = Field(4, gt=0, description="block size of the block-diagonal q/k/v")
    dropout: float = Field(0.0, ge=0.0, lt=1.0)


class XLSTMLargeConfig(Strict):
    """The mLSTM layer of xLSTM 7B (the ``xlstm`` package's ``xLSTMLarge``, the reference X-IL
    code's ``agents.backbones.xlstm``), always causal: separate q/k/v Linears (q and k of
    ``qk_dim_factor * dim``, v of ``v_dim_factor * dim``), soft-capped input and forget gates
    (``cap * tanh(x / cap)``), the mLSTM cell in its parallel form, a per-head layer norm and
    a sigmoid output gate, then an output Linear; no convolution, no up-projection. Imported
    reference runs use it (docs/import.md); it is a mixer like any other.

    Size: ``(2 * qk_dim_factor + 2 * v_dim_factor + v_dim_factor) * dim**2`` plus the gates;
    at the defaults 3.5 ``dim**2`` (the Transformer's 4 ``dim**2``). ``n_heads`` split both
    the q/k and the v widths.
    """

    type: Literal["xlstm_large"] = "xlstm_large"
    n_heads: int = Field(4, gt=0, description="mLSTM heads over the q/k and v widths")
    qk_dim_factor: float = Field(0.5, gt=0, description="q/k width = qk_dim_factor * dim")
    v_dim_factor: float = Field(1.0, gt=0, description="v width = v_dim_factor * dim")
    gate_soft_cap: float | None = Field(15.0, gt=0, description="None: gates not capped")
    bias: bool = Field(False, description="bias of the q/k/v, output-gate and output Linears")
    norm_eps: float = Field(1e-6, gt=0, description="epsilon of the per-head layer norm")
    cell_eps: float = Field(1e-6, gt=0, description="epsilon of the cell's normaliser")


BackboneConfig = Annotated[
    TransformerConfig | MambaConfig | XLSTMConfig | XLSTMLargeConfig, Field(discriminator="type")
]

# --------------------------------------------------------------------------- architectures


class DecoderOnlyConfig(Strict):
    """One stack over ``[noise level, goal, obs..., noisy actions]``; AdaLN on the noise level."""

    type: Literal["decoder_only"] = "decoder_only"
    n_layers: int = Field(4, ge=1)
    adaln: bool = True
    mlp_ratio: float = Field(4.0, gt=0)
    dropout: float = Field(0.0, ge=0.0, lt=1.0)


class EncoderDecoderConfig(Strict):
    """Encoder over ``[obs tokens..., learned context token]``, run once per request; decoder
    over the noisy action tokens, AdaLN-conditioned on (context token + noise level), with
    optional cross-attention to every encoder token (Transformer backbone only)."""

    type: Literal["encoder_decoder"] = "encoder_decoder"
    n_encoder_layers: int = Field(2, ge=1)
    n_decoder_layers: int = Field(4, ge=1)
    mlp_ratio: float = Field(4.0, gt=0)
    dropout: float = Field(0.0, ge=0.0, lt=1.0)
    cross_attention: bool = False


class ReferenceDecoderOnlyConfig(Strict):
    """The reference X-IL code's decoder-only layout, so an imported run computes what it
    computed there (docs/import.md). One causal stack of RMSNorm blocks (attention with
    separate q/k/v, RMS-normed q and k per head; SwiGLU MLP), no AdaLN, over
    ``[time, goal..., Linear(obs)..., Linear(noisy actions)]`` with one learned position
    embedding over goal, obs and action tokens (none on the time token). ``time_embedding``
    "none" is its behaviour-cloning form: no time token, and learned action queries in place of
    the noisy actions. The backbone is the transformer's (n_heads, causal), or
    ``xlstm_large``: then the stack is the reference's xLSTM blocks (RMSNorm, mLSTM layer,
    RMSNorm, SwiGLU feed-forward; reference.ReferenceXLSTMStack)."""

    type: Literal["reference_decoder_only"] = "reference_decoder_only"
    n_layers: int = Field(4, ge=1)
    # beso: sinusoid of the level (log(sigma) / 4) -> Linear -> Mish -> Linear;
    # ddpm: the same of level * level_scale (the integer timestep);
    # rf: cos/sin features of 1000 t (256 of them) -> Linear -> SiLU -> Linear.
    time_embedding: Literal["beso", "ddpm", "rf", "none"] = "beso"
    level_scale: float = Field(1.0, gt=0)
    goal_tokens: int = Field(
        0, ge=0, description="the first obs tokens are goal tokens, already embedded"
    )
    pos_emb: bool = True
    linear_output: bool = Field(True, description="False: Linear(D, 100) -> GELU -> Linear")
    qk_norm: bool = True
    bias: bool = Field(False, description="bias of the attention output and MLP output")


class ReferenceEncoderDecoderConfig(Strict):
    """The reference X-IL code's encoder-decoder with a context token and an AdaLN decoder
    (``Noise_EncDec``, forward_type context_token, no use_ada_conditioning), for imported runs
    (docs/import.md). The encoder (the same RMSNorm blocks as ``reference_decoder_only``) runs
    over ``[time, goal..., Linear(obs)..., context token]`` each step, as the time token is
    its input; its last output conditions every decoder block over the noisy action tokens
    through AdaLN (``SiLU -> Linear(D, 6D)``: shift, scale, gate for attention and MLP;
    ``x + gate * f(shift + norm(x) * scale)``). One learned position embedding covers goal,
    obs and action tokens. The backbone is the transformer's (n_heads, causal)."""

    type: Literal["reference_encoder_decoder"] = "reference_encoder_decoder"
    encoder_layers: int = Field(4, ge=1)
    decoder_layers: int = Field(6, ge=1)
    # "none": behaviour cloning (the reference's EncDec): no time token, learned action
    # queries (no position embedding) in place of the noisy actions; cross_attn only.
    time_embedding: Literal["beso", "rf", "none"] = "beso"
    level_scale: float = Field(1.0, gt=0)
    goal_tokens: int = Field(
        0, ge=0, description="the first obs tokens are goal tokens, already embedded"
    )
    linear_output: bool = Field(True, description="False: Linear(D, 100) -> GELU -> Linear")
    qk_norm: bool = True
    bias: bool = Field(False, description="bias of the attention output and MLP output")
    # context_token: the encoder's context-token output conditions AdaLN decoder blocks;
    # cross_attn: no context token; the decoder blocks (self-attention, cross-attention to
    # every encoder output, MLP; no AdaLN) attend to the encoder's outputs, the cross
    # attention causal as the reference's (action token i sees encoder tokens 0..i).
    forward_type: Literal["context_token", "cross_attn"] = "context_token"

    @model_validator(mode="after")
    def _check_bc(self) -> ReferenceEncoderDecoderConfig:
        if self.time_embedding == "none" and self.forward_type != "cross_attn":
            raise ValueError(
                "time_embedding 'none' (behaviour cloning) needs forward_type 'cross_attn' "
                "(the reference's EncDec form that is imported)"
            )
        return self


ArchitectureConfig = Annotated[
    DecoderOnlyConfig
    | EncoderDecoderConfig
    | ReferenceDecoderOnlyConfig
    | ReferenceEncoderDecoderConfig,
    Field(discriminator="type"),
]

# --------------------------------------------------------------------------- heads


class BesoConfig(Strict):
    """BESO: EDM-preconditioned score model, exponential sigma schedule, DDIM sampler."""

    type: Literal["beso"] = "beso"
    sigma_data: float = Field(0.5, gt=0)
    sigma_min: float = Field(0.001, gt=0)
    sigma_max: float = Field(80.0, gt=0)
    # Log-logistic training density of sigma (location log(sigma_data), this scale).
    train_scale: float = Field(0.5, gt=0)
    # ddim: deterministic (equal to Euler on the probability-flow ODE in sigma);
    # euler_ancestral: adds fresh noise each step, as in the BESO paper.
    sampler: Literal["ddim", "euler_ancestral"] = "ddim"
    default_steps: int = Field(4, ge=1)
    max_steps: int = Field(64, ge=1)

    @model_validator(mode="after")
    def _check(self) -> BesoConfig:
        if self.sigma_min >= self.sigma_max:
            raise ValueError(
                f"sigma_min ({self.sigma_min}) must be below sigma_max ({self.sigma_max})"
            )
        if self.default_steps > self.max_steps:
            raise ValueError(
                f"default_steps ({self.default_steps}) exceeds max_steps ({self.max_steps})"
            )
        return self


class DDPMConfig(Strict):
    """DDPM. Trained on ``train_timesteps`` noise levels (not the reference code's 4),
    sampled DDIM-style on any strided subset: the step count stays a choice."""

    type: Literal["ddpm"] = "ddpm"
    # What the network predicts. "epsilon" (the reference code's) estimates the actions as
    # (x - sqrt(1 - ab) eps) / sqrt(ab), which multiplies any numerical error by
    # 1/sqrt(ab_T) (about 2000 at 100 cosine timesteps): torch and onnxruntime then differ by
    # up to 1e-3 on the actions. "v" (v = sqrt(ab) eps - sqrt(1 - ab) a, Salimans & Ho) is
    # the same model reparameterized and well conditioned at every t, so it is the default.
    prediction: Literal["v", "epsilon"] = "v"
    train_timesteps: int = Field(100, ge=1)
    beta_schedule: Literal["cosine", "linear"] = "cosine"
    # 0: deterministic DDIM; 1: as much fresh noise per step as ancestral DDPM sampling.
    eta: float = Field(0.0, ge=0.0, le=1.0)
    default_steps: int = Field(4, ge=1)
    # Clip each step's clean-action estimate to the normalized training range, widened
    # clip_sample times about its centre (min-max actions: [-clip_sample, clip_sample];
    # None: no clip). Near t = T the estimate divides by sqrt(alpha-bar) ~ 1e-3, so
    # clipping keeps the first steps well-conditioned.
    clip_sample: float | None = Field(1.0, gt=0)
    # Round the betas to float32 before alpha-bar is formed, as the reference X-IL code
    # stores them (torch float32): with epsilon prediction at few timesteps, 1/sqrt(ab_T)
    # (83 at T = 4) turns that rounding into 1e-3 on the actions, so imported runs need it.
    betas_float32: bool = False

    @model_validator(mode="after")
    def _check(self) -> DDPMConfig:
        if self.default_steps > self.train_timesteps:
            raise ValueError(
                f"default_steps ({self.default_steps}) exceeds train_timesteps "
                f"({self.train_timesteps})"
            )
        return self


class RFConfig(Strict):
    """Rectified flow / flow matching: x_t = (1 - t) a + t eps, velocity target eps - a,
    Euler integration from t = 1 to 0."""

    type: Literal["rf"] = "rf"
    default_steps: int = Field(4, ge=1)
    max_steps: int = Field(64, ge=1)

    @model_validator(mode="after")
    def _check(self) -> RFConfig:
        if self.default_steps > self.max_steps:
            raise ValueError(
                f"default_steps ({self.default_steps}) exceeds max_steps ({self.max_steps})"
            )
        return self


class BCConfig(Strict):
    """Behaviour cloning: one deterministic regression (MSE); exactly one step."""

    type: Literal["bc"] = "bc"


HeadConfig = Annotated[BesoConfig | DDPMConfig | RFConfig | BCConfig, Field(discriminator="type")]

# --------------------------------------------------------------------------- policy


class NormalizationConfig(Strict):
    """How the statistics are fitted (docs/numerics.md). They are stored full-frame-shaped
    with the checkpoint, so serving applies them elementwise whatever was chosen here."""

    observations: Literal["gaussian", "none"] = "gaussian"
    actions: Literal["minmax", "gaussian", "none"] = "minmax"
    # Keys whose frame is (N points, C channels) with interchangeable points: one shift and
    # scale per channel over all points, so the normalized cloud stays a set (the max-pool
    # of a point encoder relies on it). None: the keys the point-cloud encoders read;
    # () fits every key per element (what checkpoints before this option were fitted with).
    per_channel: tuple[str, ...] | None = None
    # Float keys left as they are (shift 0, scale 1), e.g. already-normalized inputs.
    unnormalized: tuple[str, ...] = ()


class PolicyConfig(Strict):
    """A point in the X-IL design space: encoders x backbone x architecture x head."""

    dim: int = Field(128, gt=0, description="token width D")
    obs_history: int = Field(1, ge=1)
    chunk: int = Field(10, ge=1, description="actions per predicted chunk")
    encoders: tuple[EncoderConfig, ...] = Field(min_length=1)
    backbone: BackboneConfig = TransformerConfig()
    architecture: ArchitectureConfig = DecoderOnlyConfig()
    head: HeadConfig = BesoConfig()
    normalization: NormalizationConfig = NormalizationConfig()

    @model_validator(mode="after")
    def _check(self) -> PolicyConfig:
        # Attention heads split dim; xLSTM's heads split its own inner width.
        heads = self.backbone.n_heads if isinstance(self.backbone, TransformerConfig) else 1
        if self.dim % heads:
            raise ValueError(f"dim ({self.dim}) must be divisible by backbone.n_heads ({heads})")
        self._check_language()
        self._check_normalization()
        return self

    def _check_normalization(self) -> None:
        norm, keys = self.normalization, self.observation_keys()
        for field in ("per_channel", "unnormalized"):
            unknown = [k for k in getattr(norm, field) or () if k not in keys]
            if unknown:
                raise ValueError(
                    f"normalization.{field} names {unknown}, which no encoder reads "
                    f"(observation keys: {list(keys)})"
                )

    def _check_language(self) -> None:
        languages = [e.type for e in self.encoders if isinstance(e, LanguageConfig)]
        if len(languages) > 1:
            raise ValueError(
                f"at most one language encoder per policy (one instruction per request), got "
                f"{languages}"
            )
        for i, enc in enumerate(self.encoders):
            if isinstance(enc, ResNetEncoderConfig) and enc.film and not languages:
                raise ValueError(
                    f"encoders[{i}] (resnet) has film: true, which conditions on the "
                    "instruction, but no language encoder is configured: add "
                    "{type: task_embedding, instructions: [...]} or {type: clip} to encoders, "
                    "or set film: false"
                )

    def language(self) -> LanguageConfig | None:
        """The language encoder's config, None for a policy without language goals."""
        return next((e for e in self.encoders if isinstance(e, LanguageConfig)), None)

    def per_channel_keys(self) -> tuple[str, ...]:
        """Observation keys normalized per channel over their point axis."""
        if self.normalization.per_channel is not None:
            return self.normalization.per_channel
        points = (DP3EncoderConfig, PointAttentionEncoderConfig)
        return tuple(e.key for e in self.encoders if isinstance(e, points))

    def observation_keys(self) -> tuple[str, ...]:
        """Every observation key some encoder reads, in first-use order."""
        keys: list[str] = []
        for enc in self.encoders:
            keys.extend(k for k in enc.keys if k not in keys)
        return tuple(keys)

    def components(self) -> dict[str, str]:
        return {
            "encoders": "+".join(e.type for e in self.encoders),
            "backbone": self.backbone.type,
            "architecture": self.architecture.type,
            "head": self.head.type,
        }


def set_override(data: dict[str, Any], dotted: str, value: Any) -> None:
    """Apply ``a.b.c=value`` to a nested dict (lists indexed by number): CLI overrides."""
    parts = dotted.split(".")
    node: Any = data
    for part in parts[:-1]:
        node = node[int(part)] if isinstance(node, list) else node.setdefault(part, {})
    last = parts[-1]
    if isinstance(node, list):
        node[int(last)] = value
    else:
        node[last] = value


def parse_value(text: str) -> Any:
    """CLI override values are JSON when they parse as JSON, else strings."""
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def parse_overrides(items: list[str]) -> dict[str, Any]:
    """``["a.b=1", "c=x"]`` -> ``{"a.b": 1, "c": "x"}``; refuses an item without ``=``."""
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise ValueError(f"override {item!r} is not KEY=VALUE")
        out[key] = parse_value(value)
    return out

"""Runs of the reference X-IL code (ALRhub/X_IL) -> this project's model directory.

A reference run directory holds ``.hydra/config.yaml`` (the composed config, with ``${...}``
interpolations), ``model_state_dict.pth`` (``torch.save(agent.state_dict())``) and
``model_scaler.pkl`` (a pickled ``agents.utils.scaler.MinMaxScaler``); a goal-conditioned run
also needs its suite's task-embedding pickle (``task_embeddings/<suite>.pkl``, in the run
directory or given). Nothing is executed: the weights are read by
``torch.load(weights_only=True)``, the pickles by :mod:`xil_server.importers.safe_pickle`.

The mapping is explicit and total: every reference tensor is renamed, folded or dropped with a
reason (recorded in the model's provenance), every tensor of the built policy is filled, and
anything else is refused naming the key and what is supported (docs/import.md).
"""

from __future__ import annotations

import hashlib
import re
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from xil_server.config import (
    BCConfig,
    BesoConfig,
    DDPMConfig,
    HeadConfig,
    ObservationSpec,
    PolicyConfig,
    PolicySpec,
    RFConfig,
)
from xil_server.importers import safe_pickle
from xil_server.normalization import Affine, Normalizer


class ImportRefused(ValueError):
    """The run uses something the importer cannot map; the message names the key."""


AGENTS = "agents"
# agent class -> (model class, path of the denoiser network in the state dict, its config
# key under agents.model, time embedding)
SUPPORTED: dict[str, tuple[str, str, str, str]] = {
    "agents.beso_agent.BesoAgent": (
        "agents.models.beso.models.edm_diffusion.score_wrappers.GCDenoiser",
        "model.inner_model.", "inner_model", "beso",
    ),
    "agents.fm_agent.FM_Agent": (
        "agents.models.flow_matching.rf.RF", "model.model.", "backbones", "rf",
    ),
    "agents.ddpm_agent.DDPM_Agent": (
        "agents.models.ddpm.ddpm.Diffusion", "model.model.", "inner_model", "ddpm",
    ),
    "agents.bc_agent.BC_Agent": (
        "agents.models.bc.bc.BC_Policy", "model.model.", "backbones", "none",
    ),
}  # fmt: skip
NETWORKS = {
    "beso": "agents.backbones.decoder_only.Noise_Dec_only",
    "rf": "agents.backbones.decoder_only.Noise_Dec_only",
    "ddpm": "agents.backbones.decoder_only.Noise_Dec_only",
    "none": "agents.backbones.decoder_only.Dec_only",
}
STACK = "agents.backbones.transformer.blocks.TransformerEncoder"
# The reference's xLSTM stack (xLSTM 7B's mLSTM blocks): this project's xlstm_large mixer in
# reference.ReferenceXLSTMStack; decoder-only, no AdaLN, no in-context conditioning, on the
# native parallel kernels (the forward those kernels compute; triton's are CUDA-only).
XLSTM_STACK = "agents.backbones.xlstm.blocks.xLSTMBlockStack"
XLSTM_KERNELS = ("parallel--native_autograd", "parallel--native_custbw")
# The encoder-decoder with a context token and an AdaLN decoder (beso_encdec_transformer):
# this project's reference_encoder_decoder. Its other forms (cross attention, the AdaLN
# conditioning on time) are refused.
ENCDEC = "agents.backbones.encoder_decoder.Noise_EncDec"
ADALN_DECODER = "agents.backbones.transformer.blocks.TransformerFiLMEncoder"
ENCDEC_HEADS = ("beso", "rf")
# Cross attention (forward_type cross_attn): Noise_EncDec (BESO, RF) and BC's EncDec, with
# TransformerDecoder blocks (self-attention, cross-attention, MLP): reference_encoder_decoder
# with forward_type cross_attn.
BC_ENCDEC = "agents.backbones.encoder_decoder.EncDec"
CROSS_DECODER = "agents.backbones.transformer.blocks.TransformerDecoder"
IMAGE_ENCODER = "agents.encoders.multi_image_obs_encoder.MultiImageObsEncoder"
RGB_MODEL = "agents.encoders.resnets.BesoResNetEncoder"
# The reference's pooled point MLP (configs/agents/obs_encoders/point_mlp_pooling.yaml): one
# token per frame, this project's dp3 encoder with final_norm.
POINT_MLP_POOL = "agents.encoders.point_mlp_encoder.PointMLPEncoder_Pool"
OBS_ENCODERS = (IMAGE_ENCODER, POINT_MLP_POOL)
# The reference's observation key of point clouds -> this project's (the simulator clients').
POINT_CLOUD_KEY = ("point_cloud", "pointcloud")
# The reference LiberoDataset's robot_states: these keys of the demos, concatenated.
ROBOT_STATES = (("joint_states", 7), ("gripper_states", 2))
# Language encoders whose output the run never used: its goal is the suite's precomputed
# embedding (obs["lang_emb"]), so their weights are dropped.
LANGUAGE = ("torch.nn.Identity", "agents.encoders.clip_lang_encoder.LangClip")
# torchvision ResNet as nn.Sequential(*children[:-1]) -> this project's trunk names
TRUNK = {"0": "conv1", "1": "bn1", "4": "layer1", "5": "layer2", "6": "layer3", "7": "layer4"}


# --------------------------------------------------------------------------- config


def load_yaml_config(file: Path) -> dict[str, Any]:
    """The run's ``.hydra/config.yaml`` with its interpolations resolved: ``${a.b}`` (absolute
    keys) and ``${add:x,y}`` (the resolver the reference's run.py registers)."""
    import yaml

    raw = yaml.safe_load(file.read_text())
    if not isinstance(raw, dict):
        raise ImportRefused(f"{file}: not a Hydra config (a mapping)")
    return _resolve(raw, raw, file, ())


_INTERP = re.compile(r"\$\{([^}]*)\}")


def _lookup(root: Mapping[str, Any], dotted: str, file: Path, seen: tuple[str, ...]) -> Any:
    if dotted in seen:
        raise ImportRefused(f"{file}: interpolation cycle through ${{{dotted}}}")
    node: Any = root
    for part in dotted.split("."):
        if not isinstance(node, Mapping) or part not in node:
            raise ImportRefused(f"{file}: interpolation ${{{dotted}}} names no key")
        node = node[part]
    return _resolve(node, root, file, (*seen, dotted))


def _resolve(node: Any, root: Mapping[str, Any], file: Path, seen: tuple[str, ...]) -> Any:
    if isinstance(node, dict):
        return {k: _resolve(v, root, file, seen) for k, v in node.items()}
    if isinstance(node, list):
        return [_resolve(v, root, file, seen) for v in node]
    if not isinstance(node, str) or "${" not in node:
        return node

    def one(expr: str) -> Any:
        if expr.startswith("add:"):
            args = [a.strip() for a in expr[4:].split(",")]
            return sum(_lookup(root, a[2:-1], file, seen) if a.startswith("${") else float(a)
                       for a in args)  # fmt: skip
        if ":" in expr:
            raise ImportRefused(f"{file}: resolver ${{{expr}}} is not supported (only add)")
        return _lookup(root, expr, file, seen)

    whole = _INTERP.fullmatch(node)
    if whole:
        return one(whole.group(1))
    return _INTERP.sub(lambda m: str(one(m.group(1))), node)


def _get(cfg: Mapping[str, Any], dotted: str, default: Any = ...) -> Any:
    node: Any = cfg
    for part in dotted.split("."):
        if not isinstance(node, Mapping) or part not in node:
            if default is ...:
                raise ImportRefused(f"config key {dotted!r} is missing")
            return default
        node = node[part]
    return node


def _require(value: Any, expected: Any, key: str, what: str) -> None:
    ok = value in expected if isinstance(expected, tuple) else value == expected
    if not ok:
        raise ImportRefused(f"{key} = {value!r} is not supported: {what}")


# --------------------------------------------------------------------------- run


@dataclass
class ReferenceRun:
    directory: Path
    config: dict[str, Any]
    weights: dict[str, np.ndarray]
    scaler: safe_pickle.Record
    task_embeddings: dict[str, np.ndarray] | None
    weights_file: Path
    files: dict[str, str] = field(default_factory=dict)  # name -> sha256
    # Points per cloud of a point-cloud run: the reference's config does not say (its encoder
    # takes any number), this project's spec does (a fixed (N, C) per frame).
    points: int | None = None


def _sha256(file: Path) -> str:
    return hashlib.sha256(file.read_bytes()).hexdigest()


def _numpy(value: Any, what: str) -> np.ndarray:
    if hasattr(value, "detach"):
        return value.detach().cpu().numpy()
    if isinstance(value, np.ndarray):
        return value
    raise ImportRefused(f"{what}: expected a tensor or array, got {type(value).__name__}")


def read_run(
    run: Path,
    weights: str | None = None,
    task_embeddings: Path | None = None,
    points: int | None = None,
) -> ReferenceRun:
    """Read a reference run directory (nothing executed). ``points``: the cloud size of a
    point-cloud run's observations."""
    import torch

    run = Path(run)
    config_file = run / ".hydra" / "config.yaml"
    if not config_file.is_file():
        raise ImportRefused(f"{config_file}: missing (a reference run is a Hydra run directory)")
    cfg = load_yaml_config(config_file)
    weights_file = run / (f"{weights}.pth" if weights else "model_state_dict.pth")
    if not weights_file.is_file():
        raise ImportRefused(f"{weights_file}: missing (pass --weights NAME for NAME.pth)")
    state = torch.load(weights_file, weights_only=True, map_location="cpu")
    tensors = {k: _numpy(v, f"{weights_file}:{k}") for k, v in state.items()}
    scaler_file = run / "model_scaler.pkl"
    if not scaler_file.is_file():
        raise ImportRefused(f"{scaler_file}: missing (the action scaler travels with the run)")
    scaler = safe_pickle.load(scaler_file)
    if not isinstance(scaler, safe_pickle.Record):
        raise ImportRefused(f"{scaler_file}: expected a pickled scaler, got {type(scaler)}")
    files = {p.name: _sha256(p) for p in (config_file, weights_file, scaler_file)}
    embeddings = None
    if _get(cfg, "goal_conditioned", True):
        suite = _get(cfg, "task_suite")
        file = task_embeddings or run / "task_embeddings" / f"{suite}.pkl"
        if not Path(file).is_file():
            raise ImportRefused(
                f"{file}: missing: a goal-conditioned run needs its suite's task embeddings "
                f"(the reference repository's task_embeddings/{suite}.pkl): pass "
                "--task-embeddings FILE"
            )
        table = safe_pickle.load(file)
        if not isinstance(table, dict):
            raise ImportRefused(f"{file}: expected a dict of task -> embedding")
        embeddings = {str(k): _numpy(v, f"{file}:{k}").reshape(-1) for k, v in table.items()}
        files[Path(file).name] = _sha256(Path(file))
    return ReferenceRun(run, cfg, tensors, scaler, embeddings, weights_file, files, points)


# --------------------------------------------------------------------------- mapping


@dataclass
class Imported:
    config: PolicyConfig
    spec: PolicySpec
    weights: dict[str, np.ndarray]
    normalizer: Normalizer
    mapping: dict[str, str]  # reference key -> this project's key, or what was done with it
    combination: str


def instruction(task: str) -> str:
    """A suite's task name as the instruction a client sends ("pick_up_x" -> "pick up x")."""
    return task.replace("_", " ")


def _head(agent_cfg: Mapping[str, Any], kind: str, cfg: Mapping[str, Any]) -> HeadConfig:
    model = agent_cfg["model"]
    if kind == "beso":
        _require(agent_cfg.get("sampler_type"), ("ddim", "euler_ancestral"),
                 "agents.sampler_type", "supported: ddim, euler_ancestral")  # fmt: skip
        _require(agent_cfg.get("noise_scheduler"), "exponential",
                 "agents.noise_scheduler", "supported: exponential")  # fmt: skip
        steps = int(agent_cfg["num_sampling_steps"])
        return BesoConfig(
            sigma_data=float(model.get("sigma_data", agent_cfg.get("sigma_data", 0.5))),
            sigma_min=float(agent_cfg["sigma_min"]),
            sigma_max=float(agent_cfg["sigma_max"]),
            sampler=agent_cfg["sampler_type"],
            default_steps=steps,
            max_steps=max(64, steps),
        )
    if kind == "rf":
        _require(bool(model.get("ln", False)), False, "agents.model.ln", "supported: false")
        steps = int(agent_cfg.get("sampling_steps", 50))
        return RFConfig(default_steps=steps, max_steps=max(64, steps))
    if kind == "ddpm":
        _require(model.get("predict_epsilon", True), True, "agents.model.predict_epsilon",
                 "supported: true (epsilon prediction)")  # fmt: skip
        _require(model.get("beta_schedule"), ("cosine", "linear"), "agents.model.beta_schedule",
                 "supported: cosine")  # fmt: skip
        _require(model.get("beta_schedule"), "cosine", "agents.model.beta_schedule",
                 "supported: cosine (the reference's linear schedule is not rescaled to T)")  # fmt: skip
        _require(bool(model.get("diffusion_x", False)), False, "agents.model.diffusion_x",
                 "supported: false")  # fmt: skip
        n = int(model["n_timesteps"])
        # The reference samples ancestrally over every timestep: DDIM with eta 1 over all of
        # them is that sampler; other step counts take strided subsets.
        return DDPMConfig(prediction="epsilon", train_timesteps=n, beta_schedule="cosine",
                          eta=1.0, default_steps=n, clip_sample=None,
                          betas_float32=True)  # fmt: skip
    return BCConfig()


def _rgb_keys(enc: Mapping[str, Any]) -> list[tuple[str, tuple[int, ...]]]:
    out = []
    for key, attr in _get(enc, "shape_meta.obs").items():
        _require(attr.get("type"), "rgb", f"agents.obs_encoders.shape_meta.obs.{key}.type",
                 "supported: rgb")  # fmt: skip
        out.append((key, tuple(int(s) for s in attr["shape"])))
    return sorted(out)  # the reference's MultiImageObsEncoder sorts its rgb keys


def map_run(run: ReferenceRun) -> Imported:
    cfg = run.config
    agent = _get(cfg, AGENTS)
    target = agent.get("_target_")
    if target not in SUPPORTED:
        raise ImportRefused(
            f"agents._target_ = {target!r} is not supported; supported: {', '.join(SUPPORTED)}"
        )
    model_target, prefix, network_key, kind = SUPPORTED[target]
    _require(_get(agent, "model._target_"), model_target, "agents.model._target_",
             f"{target} runs {model_target}")  # fmt: skip
    net = _get(agent, f"model.{network_key}")
    encdecs = {**{k: ENCDEC for k in ENCDEC_HEADS}, "none": BC_ENCDEC}
    networks = (NETWORKS[kind], encdecs[kind]) if kind in encdecs else (NETWORKS[kind],)
    _require(net.get("_target_"), networks, f"agents.model.{network_key}._target_",
             f"supported: {' or '.join(networks)} (decoder-only; encoder-decoder with a "
             "context token and AdaLN decoder, or with a cross-attention decoder)")  # fmt: skip
    encdec = net["_target_"] in (ENCDEC, BC_ENCDEC)
    forward = "context_token"
    if encdec:
        key = f"agents.model.{network_key}"
        # both classes default to cross_attn; BC's context-token form is not mapped
        forward = net.get("forward_type", "cross_attn")
        forwards = ("cross_attn",) if kind == "none" else ("context_token", "cross_attn")
        _require(forward, forwards, f"{key}.forward_type",
                 f"supported: {', '.join(forwards)} (context_token: the AdaLN decoder; "
                 "cross_attn: the cross-attention decoder)")  # fmt: skip
        decoder = net["decoder"]
        cross = forward == "cross_attn"
        want = CROSS_DECODER if cross else ADALN_DECODER
        _require(decoder.get("_target_"), want, f"{key}.decoder._target_",
                 f"supported with forward_type {forward}: {want}")  # fmt: skip
        for name in ("n_heads", "embed_dim", "causal", "qk_norm", "bias"):
            _require(decoder.get(name), net["encoder"].get(name), f"{key}.decoder.{name}",
                     f"supported: the encoder's ({net['encoder'].get(name)!r})")  # fmt: skip
        _require(bool(decoder.get("use_cross_attention", cross)), cross,
                 f"{key}.decoder.use_cross_attention",
                 f"supported with forward_type {forward}: {str(cross).lower()}")  # fmt: skip
    stack = net["encoder"]
    stacks = (STACK,) if encdec else (STACK, XLSTM_STACK)
    _require(stack.get("_target_"), stacks, f"agents.model.{network_key}.encoder._target_",
             f"supported: {' or '.join(stacks)} (Mamba needs CUDA kernels; xLSTM with the "
             "decoder-only network only)")  # fmt: skip
    xlstm = stack["_target_"] == XLSTM_STACK
    if xlstm:
        backbone = _xlstm_backbone(stack, f"agents.model.{network_key}.encoder")
        n_layers = int(stack["num_blocks"])
    else:
        backbone = {"type": "transformer", "n_heads": int(stack["n_heads"]),
                    "causal": bool(stack.get("causal", True))}  # fmt: skip
        n_layers = int(stack["n_layers"])
    _require(bool(net.get("use_ada_conditioning", False)), False,
             f"agents.model.{network_key}.use_ada_conditioning", "supported: false")  # fmt: skip
    _require(bool(agent.get("if_film_condition", False)), False, "agents.if_film_condition",
             "supported: false")  # fmt: skip
    states = bool(agent.get("if_robot_states", False))
    lang = _get(agent, "language_encoders._target_", "torch.nn.Identity")
    _require(lang, LANGUAGE, "agents.language_encoders._target_", f"supported: {LANGUAGE}")
    enc = agent["obs_encoders"]
    _require(enc.get("_target_"), OBS_ENCODERS, "agents.obs_encoders._target_",
             f"supported: {IMAGE_ENCODER} (ResNet), {POINT_MLP_POOL} (point_mlp_pooling); "
             "hub-loaded encoders (CLIP, DINOv2, SigLIP, pretrained ResNets), the per-point "
             "MLP, the point attention and point+image encoders are not imported")  # fmt: skip
    dim = int(net["embed_dim"])
    goal = bool(net.get("goal_conditioned", True))
    obs_history = int(agent.get("obs_seq_len", 1))
    if enc["_target_"] == POINT_MLP_POOL:
        encoder, observations, per_frame = _point_encoder(enc, dim, run.points)
    else:
        encoder, observations, per_frame = _image_encoder(enc, dim)
    state_encoder = None
    if states:
        state_encoder, state_specs = _state_encoder(agent, dim)
        observations = (*observations, *state_specs)
        per_frame += 1
    n_tokens = int(net["obs_seq_len"])
    _require(n_tokens, per_frame * obs_history, f"agents.model.{network_key}.obs_seq_len",
             f"must be obs tokens per frame x obs_seq_len ({per_frame} x {obs_history})")  # fmt: skip
    encoders: list[dict[str, Any]] = []
    if goal:
        assert run.task_embeddings is not None
        encoders.append({"type": "task_embedding",
                         "instructions": [instruction(t) for t in run.task_embeddings]})  # fmt: skip
    encoders.append(encoder)
    if state_encoder is not None:
        encoders.append(state_encoder)
    architecture: dict[str, Any] = {
            "type": "reference_decoder_only",
            "n_layers": n_layers,
            "time_embedding": kind,
            "level_scale": float(_get(agent, "model.n_timesteps")) if kind == "ddpm" else 1.0,
            "goal_tokens": 1 if goal else 0,
            "pos_emb": bool(net.get("use_pos_emb", True)) if kind != "none" else True,
            "linear_output": bool(net.get("linear_output", False)),
            "qk_norm": bool(stack.get("qk_norm", True)),
            "bias": bool(stack.get("bias", False)),
    }  # fmt: skip
    if encdec:
        architecture = {
            "type": "reference_encoder_decoder",
            "encoder_layers": n_layers,
            "decoder_layers": int(net["decoder"]["n_layers"]),
            "time_embedding": kind,
            "goal_tokens": architecture["goal_tokens"],
            "forward_type": forward,
            "linear_output": architecture["linear_output"],
            "qk_norm": architecture["qk_norm"],
            "bias": architecture["bias"],
        }
    config = PolicyConfig.model_validate({
        "dim": dim,
        "obs_history": obs_history,
        "chunk": int(net["action_seq_len"]),
        "encoders": encoders,
        "backbone": backbone,
        "architecture": architecture,
        "head": _head(agent, kind, cfg).model_dump(),
        "normalization": {"observations": "none", "actions": "minmax"},
    })  # fmt: skip
    action_dim = int(net["action_dim"])
    normalizer, low, high = _normalizer(run.scaler, action_dim, observations)
    spec = PolicySpec(
        observations=observations,
        action_dim=action_dim,
        action_low=low,
        action_high=high,
        task=str(_get(cfg, "task_suite", "")) or None,
    )
    cams = list(encoder["keys"]) if encoder["type"] == "resnet" else []
    weights, mapping = _map_weights(run, prefix, kind, cams, goal, states)
    combination = f"{kind}/{net['_target_']}/{enc['_target_'].rsplit('.', 1)[-1]}"
    return Imported(config, spec, weights, normalizer, mapping, combination)


def _state_encoder(
    agent: Mapping[str, Any], dim: int
) -> tuple[dict[str, Any], tuple[ObservationSpec, ...]]:
    """``if_robot_states``: the reference's ``state_emb`` Linear(state_dim, latent_dim) over its
    LiberoDataset's ``robot_states`` (``joint_states`` (7) and ``gripper_states`` (2)
    concatenated), one token per frame after the perceptual tokens -> this project's state
    encoder over those two keys with one Linear (``n_layers: 1``)."""
    state_dim = int(_get(agent, "state_dim"))
    _require(state_dim, sum(n for _, n in ROBOT_STATES), "agents.state_dim",
             "supported: LIBERO's robot_states (joint_states 7 + gripper_states 2)")  # fmt: skip
    latent = int(_get(agent, "latent_dim"))
    _require(latent, dim, "agents.latent_dim", f"must equal the network's embed_dim ({dim})")
    encoder = {"type": "state", "keys": [k for k, _ in ROBOT_STATES], "n_layers": 1,
               "hidden_dim": dim}  # fmt: skip
    return encoder, tuple(ObservationSpec(name=k, shape=(n,)) for k, n in ROBOT_STATES)


def _xlstm_backbone(stack: Mapping[str, Any], key: str) -> dict[str, Any]:
    """xLSTMBlockStack -> this project's xlstm_large mixer (its xLSTMLargeConfig defaults:
    q/k half the width, soft cap 15, no biases, eps 1e-6: xLSTMBlockStack sets no other)."""
    _require(bool(stack.get("adaLN_zero", False)), False, f"{key}.adaLN_zero",
             "supported: false (the decoder-only stack)")  # fmt: skip
    _require(bool(stack.get("in_context_cond", False)), False, f"{key}.in_context_cond",
             "supported: false")  # fmt: skip
    _require(stack.get("mode", "train"), "train", f"{key}.mode", "supported: train")
    _require(stack.get("chunkwise_kernel", XLSTM_KERNELS[0]), XLSTM_KERNELS,
             f"{key}.chunkwise_kernel", f"supported: {', '.join(XLSTM_KERNELS)}")  # fmt: skip
    return {"type": "xlstm_large", "n_heads": int(stack["num_heads"])}


def _image_encoder(
    enc: Mapping[str, Any], dim: int
) -> tuple[dict[str, Any], tuple[ObservationSpec, ...], int]:
    """MultiImageObsEncoder over BesoResNetEncoders -> this project's resnet (group16 norm,
    one projection per camera), its camera specs and tokens per frame (one per camera)."""
    _require(_get(enc, "rgb_model._target_"), RGB_MODEL, "agents.obs_encoders.rgb_model._target_",
             f"supported: {RGB_MODEL}")  # fmt: skip
    _require(bool(_get(enc, "rgb_model.use_mlp", True)), True,
             "agents.obs_encoders.rgb_model.use_mlp", "supported: true")  # fmt: skip
    for key, value in (("resize_shape", None), ("crop_shape", None), ("share_rgb_model", False),
                       ("imagenet_norm", True)):  # fmt: skip
        _require(enc.get(key, value), value, f"agents.obs_encoders.{key}", f"supported: {value}")
    latent = int(_get(enc, "rgb_model.latent_dim"))
    _require(latent, dim, "agents.obs_encoders.rgb_model.latent_dim",
             f"must equal the network's embed_dim ({dim}): the obs Linear is D -> D here")  # fmt: skip
    cams = _rgb_keys(enc)
    encoder = {"type": "resnet", "keys": [k for k, _ in cams], "depth": 18,
               "norm": "group16", "per_camera_projection": True}  # fmt: skip
    specs = tuple(ObservationSpec(name=k, shape=(s[1], s[2], s[0]), dtype="uint8") for k, s in cams)
    return encoder, specs, len(cams)


def _point_encoder(
    enc: Mapping[str, Any], dim: int, points: int | None
) -> tuple[dict[str, Any], tuple[ObservationSpec, ...], int]:
    """PointMLPEncoder_Pool -> this project's dp3: per-point Linear(64, 128, 256) + LayerNorm +
    ReLU, max-pool, Linear(256, D) (+ LayerNorm: final_norm); one token per frame. The
    reference reads ``obs["point_cloud"]`` (B, T, N, 3 or 6) as given (no sampling)."""
    _require(bool(enc.get("use_layer_norm", True)), True, "agents.obs_encoders.use_layer_norm",
             "supported: true (this project's dp3 normalizes every layer)")  # fmt: skip
    latent = int(enc["out_channels"])
    _require(latent, dim, "agents.obs_encoders.out_channels",
             f"must equal the network's embed_dim ({dim}): the obs Linear is D -> D here")  # fmt: skip
    if points is None:
        raise ImportRefused(
            "agents.obs_encoders: a point-cloud run takes clouds of any size and its config "
            "does not say which; pass --points N (the N points per cloud its demos had)"
        )
    rgb = bool(enc.get("use_pc_color", False))
    key = POINT_CLOUD_KEY[1]
    encoder = {"type": "dp3", "key": key, "use_rgb": rgb, "widths": [64, 128, 256],
               "final_norm": bool(enc.get("use_final_layer_norm", True))}  # fmt: skip
    return encoder, (ObservationSpec(name=key, shape=(points, 6 if rgb else 3)),), 1


def _normalizer(
    scaler: safe_pickle.Record, action_dim: int, observations: tuple[ObservationSpec, ...]
) -> tuple[Normalizer, float, float]:
    """The reference's MinMaxScaler maps [y_min, y_max] to [-1, 1]: shift (max + min) / 2,
    scale (max - min) / 2. It scales no observation: float keys (point clouds) get the
    identity (shift 0, scale 1), which the checkpoint stores as every float key's stats."""
    _require(f"{scaler.module}.{scaler.name}", "agents.utils.scaler.MinMaxScaler",
             "model_scaler.pkl", "supported: agents.utils.scaler.MinMaxScaler "
             "(scaler_type: minmax)")  # fmt: skip
    fields = scaler.fields
    if not fields.get("scale_data", True):
        raise ImportRefused("model_scaler.pkl: scale_data = False is not supported")
    lo = _numpy(fields["y_min"], "y_min").astype(np.float64)
    hi = _numpy(fields["y_max"], "y_max").astype(np.float64)
    if lo.shape != (action_dim,) or hi.shape != (action_dim,):
        raise ImportRefused(
            f"model_scaler.pkl: y_min/y_max of shape {lo.shape}, expected ({action_dim},)"
        )
    if np.any(hi <= lo):
        raise ImportRefused(
            f"model_scaler.pkl: action dimensions {np.flatnonzero(hi <= lo).tolist()} are "
            "constant; the reference divides by max - min there (its training loss is NaN)"
        )
    affine = Affine(((hi + lo) / 2).astype(np.float32), ((hi - lo) / 2).astype(np.float32))
    identity = {
        o.name: Affine(np.zeros(o.shape, np.float32), np.ones(o.shape, np.float32))
        for o in observations
        if o.dtype.startswith("float")
    }
    normalizer = Normalizer(identity, affine, (lo.astype(np.float32), hi.astype(np.float32)))
    return normalizer, float(lo.min()), float(hi.max())


def _map_weights(
    run: ReferenceRun, prefix: str, kind: str, cams: list[str], goal: bool, states: bool = False
) -> tuple[dict[str, np.ndarray], dict[str, str]]:
    """Reference state dict -> this project's names; every key accounted for."""
    out: dict[str, np.ndarray] = {}
    mapping: dict[str, str] = {}
    time_names = {
        "beso": "sigma_emb.sigma_emb.",
        "ddpm": "sigma_emb.time_emb.",
        "rf": "sigma_emb.mlp.",
    }
    rules: list[tuple[str, Callable[[str], str | None]]] = []

    def camera(rest: str) -> str | None:
        cam, _, tail = rest.partition(".")
        if cam not in cams:
            return None
        j = cams.index(cam)
        if tail.startswith("fc_layers.0."):
            return f"encoders.{int(goal)}.projs.{j}.{tail[len('fc_layers.0.') :]}"
        if tail.startswith("backbone."):
            index, _, name = tail[len("backbone.") :].partition(".")
            return (
                f"encoders.{int(goal)}.trunks.{j}.{TRUNK[index]}.{name}" if index in TRUNK else None
            )
        return None

    def network(rest: str) -> str | None:
        if kind in time_names and rest.startswith(time_names[kind]):
            index, _, name = rest[len(time_names[kind]) :].partition(".")
            shift = 1 if kind == "rf" else 0  # rf: Frequencies sits first in time_emb.net
            return f"architecture.time_emb.net.{int(index) + shift}.{name}"
        head = rest.split(".")[0]
        if head in ("tok_emb", "action_emb", "pos_emb", "query_embed", "action_pred", "encoder",
                    "decoder", "context_embed"):  # fmt: skip
            return f"architecture.{rest}"
        return None

    def points(rest: str) -> str | None:
        # PointMLPEncoder_Pool: mlp.{0,1,3,4,6,7} (Linear, LayerNorm per width) keep their
        # indices in dp3's mlp; final_layer = [Linear, LayerNorm] -> proj, final_norm.
        head, _, tail = rest.partition(".")
        index, _, name = tail.partition(".")
        if head == "mlp" and index in ("0", "1", "3", "4", "6", "7"):
            return f"encoders.{int(goal)}.mlp.{index}.{name}"
        if head == "final_layer" and index in ("0", "1"):
            return f"encoders.{int(goal)}.{('proj', 'final_norm')[int(index)]}.{name}"
        return None

    rules = [("img_encoder.key_model_map.", camera), (prefix, network)]
    if not cams:
        rules.append(("img_encoder.", points))
    goal_w = goal_b = None
    for key, value in run.weights.items():
        if states and key in ("state_emb.weight", "state_emb.bias"):
            target = f"encoders.{int(goal) + 1}.net.0.{key.rsplit('.', 1)[1]}"
            out[target], mapping[key] = value, target
            continue
        if key == "img_encoder._dummy_variable" or key.startswith("state_emb."):
            mapping[key] = "dropped: unused (no robot states; a placeholder parameter)"
            continue
        if key.startswith("language_encoder."):
            mapping[key] = "dropped: the run's goal is the precomputed task embedding"
            continue
        if key == f"{prefix}goal_emb.weight":
            goal_w, mapping[key] = value, "folded into encoders.0.table.weight"
            continue
        if key == f"{prefix}goal_emb.bias":
            goal_b, mapping[key] = value, "folded into encoders.0.table.weight"
            continue
        for start, rule in rules:
            if key.startswith(start) and (name := rule(key[len(start) :])) is not None:
                out[name] = value
                mapping[key] = name
                break
        else:
            raise ImportRefused(f"{run.weights_file}: tensor {key!r} has no mapping")
    if goal:
        if goal_w is None or goal_b is None or run.task_embeddings is None:
            raise ImportRefused(
                f"{run.weights_file}: {prefix}goal_emb.* missing for a goal-conditioned run"
            )
        import torch

        table = torch.from_numpy(np.stack(list(run.task_embeddings.values())).astype(np.float32))
        # goal token = goal_emb(embedding): one row per task, computed here once, by the same
        # float32 Linear the reference applies per request (bit for bit the same rows).
        rows = torch.nn.functional.linear(table, torch.from_numpy(goal_w), torch.from_numpy(goal_b))
        out["encoders.0.table.weight"] = rows.numpy()
    return out, mapping

"""Language goals: the task table and the CLIP text tower, FiLM-ResNet, and the instruction's
way from the wire through both runtimes (the contract tests cover the rest)."""

from __future__ import annotations

import shutil
from collections.abc import Iterator
from pathlib import Path
from typing import cast

import grpc
import numpy as np
import pytest
import torch
from pydantic import ValidationError
from safetensors.numpy import save_file

from clients.client import PolicyClient, PolicyError
from tests.conftest import (
    ENCODER_CASES,
    ENCODER_EXAMPLES,
    SPEC,
    VISION_SPEC,
    observation,
    tiny_config,
    write_model,
)
from tests.test_onnx import spawn_torch_free_server
from xil_server.checkpoint import CheckpointError
from xil_server.config import ClipTextConfig, PolicyConfig
from xil_server.encoders import ENCODERS
from xil_server.encoders.language import ClipText
from xil_server.encoders.resnet import ResNetEncoder
from xil_server.export.onnx import export_model
from xil_server.language import LANGUAGE_KEY, InstructionError, example_instructions
from xil_server.policy import Policy
from xil_server.runtime.engine import PolicyEngine, load_engine
from xil_server.runtime.onnx_runtime import LANGUAGE_FILE
from xil_server.serving.config import ServerConfig
from xil_server.serving.run import load_engine_for
from xil_server.serving.server import PolicyServer

STATE = ENCODER_EXAMPLES["state"]
TASKS = ENCODER_EXAMPLES["task_embedding"]
CLIP = ENCODER_EXAMPLES["clip"]
KNOWN = cast(list[str], TASKS["instructions"])


def language_config(language: dict[str, object]) -> PolicyConfig:
    return tiny_config(encoders=[STATE, language])


# --------------------------------------------------------------------------- config


def test_film_needs_a_language_encoder() -> None:
    with pytest.raises(
        ValidationError, match=r"encoders\[0\] \(resnet\) has film: true.*no language"
    ):
        tiny_config(encoders=[{**ENCODER_EXAMPLES["resnet"], "film": True}])


def test_one_language_encoder_per_policy() -> None:
    with pytest.raises(ValidationError, match="at most one language encoder"):
        tiny_config(encoders=[TASKS, CLIP])


def test_clip_weights_need_clip_tokenizer() -> None:
    with pytest.raises(ValidationError, match=r"tokenizer: path/to/tokenizer\.json"):
        ClipTextConfig(weights="clip.safetensors")


# --------------------------------------------------------------------------- FiLM


def film_pair() -> tuple[ResNetEncoder, ResNetEncoder, dict[str, torch.Tensor]]:
    """A fresh FiLM-ResNet and a plain ResNet with the same trunk weights, and inputs."""
    cfg = tiny_config(encoders=ENCODER_CASES["resnet_film"])
    film = ENCODERS.build(cfg.encoders[0], VISION_SPEC, cfg.dim, cfg.obs_history)
    plain_cfg = cfg.encoders[0].model_copy(update={"film": False})
    plain = ENCODERS.build(plain_cfg, VISION_SPEC, cfg.dim, cfg.obs_history)
    assert isinstance(film, ResNetEncoder) and isinstance(plain, ResNetEncoder)
    plain.load_state_dict(
        {k: v for k, v in film.state_dict().items() if not k.startswith("films.")}
    )
    obs = {k: torch.from_numpy(v) for k, v in observation(VISION_SPEC, (2, 2)).items()}
    obs[LANGUAGE_KEY] = torch.randn(2, cfg.dim)
    return film, plain, obs


def test_fresh_film_resnet_equals_plain_resnet() -> None:
    film, plain, obs = film_pair()
    torch.testing.assert_close(film(obs), plain(obs), rtol=0, atol=0)


def test_film_layers_get_gradients_and_then_condition() -> None:
    film, _, obs = film_pair()
    film(obs).square().sum().backward()
    for name, p in film.named_parameters():
        if name.startswith("films.") and name.endswith("weight"):
            assert p.grad is not None and p.grad.abs().sum() > 0, name
    assert film.films is not None
    with torch.no_grad():
        for p in film.films.parameters():
            p.add_(torch.randn_like(p) * 0.1)
        other = dict(obs, **{LANGUAGE_KEY: torch.randn_like(obs[LANGUAGE_KEY])})
        assert not torch.allclose(film(obs), film(other))


# --------------------------------------------------------------------------- instructions


@pytest.mark.parametrize("language", ["task_embedding", "clip"])
def test_instruction_changes_the_actions(tmp_path: Path, language: str) -> None:
    engine = load_engine(write_model(tmp_path / "m", language_config(ENCODER_EXAMPLES[language])))
    obs = observation(SPEC, (1, 2))
    cfg = engine.config.language()
    assert cfg is not None
    texts = example_instructions(cfg, 2)

    def act(text: str) -> np.ndarray:
        return engine.predict(obs, 4, [np.random.default_rng(0)], [text]).actions

    np.testing.assert_array_equal(act(texts[0]), act(texts[0]))
    assert not np.allclose(act(texts[0]), act(texts[1]), atol=1e-3)


def test_embeddings_are_computed_once_per_instruction(tiny_task_engine: PolicyEngine) -> None:
    calls: list[int] = []
    runtime = tiny_task_engine.runtime
    engine = PolicyEngine(runtime, tiny_task_engine.meta, tiny_task_engine.normalizer)
    assert engine.language is not None

    def counting(ids: np.ndarray) -> np.ndarray:
        calls.append(ids.shape[0])
        return runtime.embed_language(ids)

    engine.language.embed = counting
    obs = observation(SPEC, (3, 2))
    for _ in range(3):  # e.g. one session's chunks, every row's instruction seen before
        engine.predict(obs, 4, None, [KNOWN[0], KNOWN[1], KNOWN[0]])
    assert calls == [2]


def test_the_server_config_bounds_the_instruction_cache(tiny_task_model: Path) -> None:
    """``instruction_cache`` distinct instructions are kept; the least recently used goes."""
    engine = load_engine_for(tiny_task_model, ServerConfig(instruction_cache=2))
    assert engine.language is not None
    cache = engine.language
    obs = observation(SPEC, (1, 2))
    for text in (KNOWN[0], KNOWN[1], KNOWN[0], KNOWN[2]):
        engine.predict(obs, 1, None, [text])
    assert list(cache._cache) == [KNOWN[0], KNOWN[2]]


def test_clip_refuses_an_instruction_longer_than_its_context() -> None:
    with pytest.raises(InstructionError, match=r"41 tokens.*at most 40"):
        clip_encoder(ClipTextConfig.model_validate(CLIP)).tokenizer.ids(["x" * 39])


def clip_encoder(cfg: ClipTextConfig) -> ClipText:
    encoder = ENCODERS.build(cfg, SPEC, 32, 1)
    assert isinstance(encoder, ClipText)
    return encoder


def test_clip_training_path_keeps_tower_features_until_the_weights_change() -> None:
    """embed_instructions (training) equals embed (export, serving) row for row, gradients
    reach the projection, and a weight load is seen at once (nothing stale is kept)."""
    encoder = clip_encoder(ClipTextConfig.model_validate(CLIP))
    texts = ["pick up", "open it", "pick up"]

    def reference() -> torch.Tensor:
        return encoder.embed(torch.from_numpy(encoder.tokenizer.ids(texts)))

    out = encoder.embed_instructions(texts)
    torch.testing.assert_close(out, reference())
    out.sum().backward()
    assert encoder.proj.weight.grad is not None and encoder.proj.weight.grad.abs().sum() > 0
    calls = []
    hook = encoder.tower.register_forward_hook(lambda *_: calls.append(1))
    encoder.embed_instructions(texts)
    assert calls == []  # the frozen tower did not run again
    hook.remove()
    state = {k: v + 0.1 for k, v in encoder.state_dict().items()}
    encoder.load_state_dict(state)
    torch.testing.assert_close(encoder.embed_instructions(texts), reference())
    encoder.double()
    assert encoder.embed_instructions(texts).dtype == torch.float64


def test_hf_tokenizer_file(tmp_path: Path) -> None:
    """A local tokenizer.json through the tokenizers package, or a message naming it."""
    cfg = ClipTextConfig.model_validate({**CLIP, "tokenizer": str(tmp_path / "tokenizer.json")})
    try:
        from tokenizers import Tokenizer, models, pre_tokenizers
    except ImportError:
        with pytest.raises(CheckpointError, match=r"needs the tokenizers package.*\[language\]"):
            clip_encoder(cfg).tokenizer  # noqa: B018
        return
    vocab = {"<pad>": 0, "pick": 1, "up": 2, "<eot>": 258}
    tok = Tokenizer(models.WordLevel(vocab, unk_token="<pad>"))
    tok.pre_tokenizer = pre_tokenizers.Whitespace()
    tok.save(str(tmp_path / "tokenizer.json"))
    ids = clip_encoder(cfg).tokenizer.ids(["pick up"])
    assert ids[0, :2].tolist() == [1, 2] and ids.shape == (1, 40)


# --------------------------------------------------------------------------- CLIP weights


def openai_text_weights(cfg: ClipTextConfig, seed: int = 0) -> dict[str, np.ndarray]:
    """Random weights under OpenAI CLIP's state_dict names, written out here (not taken from
    our module), plus a vision key a full CLIP file has."""
    rng = np.random.default_rng(seed)
    w, e = cfg.width, cfg.embed_dim
    shapes: dict[str, tuple[int, ...]] = {
        "token_embedding.weight": (cfg.vocab_size, w),
        "positional_embedding": (cfg.context, w),
        "ln_final.weight": (w,),
        "ln_final.bias": (w,),
        "text_projection": (w, e),
        "visual.conv1.weight": (4, 3, 2, 2),
        "logit_scale": (),
    }
    for i in range(cfg.layers):
        block = f"transformer.resblocks.{i}"
        shapes |= {
            f"{block}.attn.in_proj_weight": (3 * w, w),
            f"{block}.attn.in_proj_bias": (3 * w,),
            f"{block}.attn.out_proj.weight": (w, w),
            f"{block}.attn.out_proj.bias": (w,),
            f"{block}.ln_1.weight": (w,),
            f"{block}.ln_1.bias": (w,),
            f"{block}.mlp.c_fc.weight": (4 * w, w),
            f"{block}.mlp.c_fc.bias": (4 * w,),
            f"{block}.mlp.c_proj.weight": (w, 4 * w),
            f"{block}.mlp.c_proj.bias": (w,),
            f"{block}.ln_2.weight": (w,),
            f"{block}.ln_2.bias": (w,),
        }
    # float16, as OpenAI ships them
    return {k: np.asarray(rng.standard_normal(s) * 0.1, np.float16) for k, s in shapes.items()}


def clip_with_weights(file: Path) -> PolicyConfig:
    return language_config({**CLIP, "weights": str(file), "tokenizer": "unused-tokenizer.json"})


def test_clip_loads_openai_named_safetensors(tmp_path: Path) -> None:
    file = tmp_path / "clip-text.safetensors"
    weights = openai_text_weights(ClipTextConfig.model_validate(CLIP))
    save_file(weights, str(file))
    policy = Policy(clip_with_weights(file), SPEC)
    assert isinstance(policy.language, ClipText)
    tower = policy.language.tower
    for key, value in tower.state_dict().items():
        np.testing.assert_array_equal(value.numpy(), weights[key].astype(np.float32), key)
    assert not any(p.requires_grad for p in tower.parameters())  # frozen
    # Loading a checkpoint never reads the file: its own weights replace the tower's.
    file.unlink()
    Policy(clip_with_weights(file), SPEC, pretrained=False)


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ("drop", r"'transformer\.resblocks\.1\.mlp\.c_fc\.bias' is missing"),
        ("extra layer", r"'transformer\.resblocks\.2\..*' is unexpected"),
        ("shape", r"'text_projection' has shape \[32, 8\].*expects \[32, 16\]"),
    ],
)
def test_clip_mismatched_weights_name_the_file_and_key(
    tmp_path: Path, change: str, message: str
) -> None:
    cfg = ClipTextConfig.model_validate(CLIP)
    weights = openai_text_weights(cfg)
    if change == "drop":
        del weights["transformer.resblocks.1.mlp.c_fc.bias"]
    elif change == "extra layer":
        three = openai_text_weights(cfg.model_copy(update={"layers": 3}))
        weights |= {k: v for k, v in three.items() if k.startswith("transformer.resblocks.2.")}
    else:
        weights["text_projection"] = weights["text_projection"][:, :8].copy()
    file = tmp_path / "bad.safetensors"
    save_file(weights, str(file))
    with pytest.raises(CheckpointError, match=message) as info:
        Policy(clip_with_weights(file), SPEC)
    assert str(file) in str(info.value)


# --------------------------------------------------------------------------- serving


@pytest.fixture(scope="module")
def tiny_task_model(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_model(tmp_path_factory.mktemp("models") / "tasks", language_config(TASKS))


@pytest.fixture(scope="module")
def tiny_task_engine(tiny_task_model: Path) -> PolicyEngine:
    return load_engine(tiny_task_model)


@pytest.fixture(scope="module")
def task_server(tiny_task_engine: PolicyEngine) -> Iterator[str]:
    srv = PolicyServer({"tasks": tiny_task_engine}, ServerConfig(port=0)).start()
    yield srv.target
    srv.stop()


def test_info_says_the_model_takes_an_instruction(task_server: str, server: str) -> None:
    with PolicyClient(task_server) as client, PolicyClient(server) as plain:
        metadata = dict(client.info.metadata)
        assert "language" not in plain.info.metadata
    assert metadata["language"] == "task_embedding"
    assert (
        metadata["language.instructions"]
        == '["pick up the cube", "open the door", "stack the blocks"]'
    )


def test_unknown_instruction_is_refused_and_the_server_keeps_serving(task_server: str) -> None:
    window = observation(SPEC, (2,))
    with PolicyClient(task_server) as client:
        for bad in ("fly to the moon", ""):
            with pytest.raises(PolicyError) as info:
                client.predict(window, seed=0, instruction=bad)
            assert info.value.code == grpc.StatusCode.INVALID_ARGUMENT
            assert "'pick up the cube', 'open the door', 'stack the blocks'" in info.value.message
        assert "'fly to the moon' is not in this model's task table" in _refusal(client, window)
        assert client.predict(window, seed=0, instruction=KNOWN[1]).actions.shape == (4, 7)
        with pytest.raises(PolicyError, match="'fly to the moon'") as info:
            client.session(instruction="fly to the moon")
        assert info.value.code == grpc.StatusCode.INVALID_ARGUMENT
        with client.session(instruction=KNOWN[2], seed=1) as session:
            chunk = session.step(observation(SPEC, seed=3))
            assert chunk is not None and chunk.actions.shape == (4, 7)


def _refusal(client: PolicyClient, window: dict[str, np.ndarray]) -> str:
    with pytest.raises(PolicyError) as info:
        client.predict(window, instruction="fly to the moon")
    return info.value.message


def test_an_instruction_to_a_model_without_language_is_ignored(server: str) -> None:
    window = observation(SPEC, (2,))
    with PolicyClient(server) as client:
        a = client.predict(window, seed=5).actions
        b = client.predict(window, seed=5, instruction="anything at all").actions
    np.testing.assert_array_equal(a, b)


# --------------------------------------------------------------------------- torch-free


@pytest.fixture(scope="module")
def clip_model(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_model(tmp_path_factory.mktemp("models") / "clip", language_config(CLIP))


@pytest.fixture(scope="module")
def clip_export(clip_model: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("export") / "clip-onnx"
    export_model(clip_model, out)
    return out


def test_an_export_without_its_language_graph_is_refused(clip_export: Path, tmp_path: Path) -> None:
    broken = tmp_path / "broken"
    shutil.copytree(clip_export, broken)
    (broken / LANGUAGE_FILE).unlink()
    with pytest.raises(
        CheckpointError, match=r"language\.onnx: missing \(the model takes instructions\)"
    ):
        load_engine(broken)


def test_torch_free_onnx_server_gives_the_same_actions_for_an_instruction(
    clip_model: Path, clip_export: Path
) -> None:
    proc, target = spawn_torch_free_server(clip_export, "clip")
    torch_engine = load_engine(clip_model)
    window, frame = observation(SPEC, (2,), seed=1), observation(SPEC, seed=2)
    try:
        with PolicyClient(target) as client:
            assert client.info.runtime == "onnxruntime"
            assert client.info.metadata["language"] == "clip"
            for text in ("open the door", "pick up the cube"):
                served = client.predict(window, seed=7, instruction=text).actions
                with client.session(instruction=text, seed=7) as session:
                    streamed = session.step(frame)
                ref = torch_engine.predict(
                    {k: v[None] for k, v in window.items()},
                    None,
                    [np.random.default_rng(7)],
                    [text],
                ).actions[0]
                np.testing.assert_allclose(served, ref, atol=1e-4)
                assert streamed is not None  # the session's instruction reached the model
                stream_ref = torch_engine.predict(
                    {k: np.stack([v, v])[None] for k, v in frame.items()},
                    None,
                    [np.random.default_rng(7)],
                    [text],
                ).actions[0]
                np.testing.assert_allclose(streamed.actions, stream_ref, atol=1e-4)
    finally:
        proc.terminate()
        assert proc.wait(timeout=30) == 0

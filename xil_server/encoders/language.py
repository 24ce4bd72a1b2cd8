"""Language encoders: the request's instruction -> one token (B, 1, D).

Split at the embedding (B, D) (see :mod:`xil_server.language`): :meth:`LanguageEncoder.embed`
maps token ids to the embedding once per distinct instruction, outside the encode graph;
``forward`` only reads that embedding from ``obs[LANGUAGE_KEY]``, so FiLM layers of other
encoders can read it too.
"""

from __future__ import annotations

from abc import abstractmethod
from collections.abc import Callable, Sequence
from functools import cached_property
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from xil_server.checkpoint import CheckpointError, load_tensors
from xil_server.config import ClipTextConfig, LanguageConfig, PolicySpec, TaskEmbeddingConfig
from xil_server.interfaces import ObservationEncoder
from xil_server.language import (
    DEFAULT_INSTRUCTION_CACHE,
    LANGUAGE_KEY,
    ClipTokenizer,
    TaskTable,
    instruction_tokenizer,
)


class LanguageEncoder(ObservationEncoder):
    """``embed``: token ids -> (B, D); ``forward``: obs[LANGUAGE_KEY] (B, D) -> (B, 1, D)."""

    n_tokens = 1

    def __init__(self, cfg: LanguageConfig) -> None:
        super().__init__()
        self.cfg = cfg

    @cached_property
    def tokenizer(self) -> TaskTable | ClipTokenizer:
        # Made on first use: building a policy (e.g. to load a checkpoint's weights into it)
        # needs no tokenizer file; the serving engine makes its own, at load time.
        return instruction_tokenizer(self.cfg)

    @abstractmethod
    def embed(self, ids: torch.Tensor) -> torch.Tensor:
        """Token ids from ``self.tokenizer`` (B, ...) int64 -> embedding (B, D)."""

    def embed_instructions(self, instructions: Sequence[str]) -> torch.Tensor:
        """B instructions -> (B, D); each distinct one is embedded once (a batch repeats few)."""
        unique = list(dict.fromkeys(instructions))
        device = next(self.parameters()).device
        ids = torch.from_numpy(self.tokenizer.ids(unique)).to(device)
        rows = torch.tensor([unique.index(t) for t in instructions], device=device)
        return self.embed(ids)[rows]

    def forward(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        return obs[LANGUAGE_KEY].float()[:, None]


class TaskEmbedding(LanguageEncoder):
    """A learned (n_instructions, D) table; ids are rows."""

    def __init__(
        self, cfg: TaskEmbeddingConfig, spec: PolicySpec, dim: int, obs_history: int
    ) -> None:
        super().__init__(cfg)
        self.table = nn.Embedding(len(cfg.instructions), dim)

    def embed(self, ids: torch.Tensor) -> torch.Tensor:
        return self.table(ids)


# --------------------------------------------------------------------------- CLIP


class CausalSelfAttention(nn.Module):
    """nn.MultiheadAttention's parameter names (as in OpenAI's state_dict), computed with
    scaled_dot_product_attention: (B, L, W) -> (B, L, W)."""

    def __init__(self, width: int, heads: int) -> None:
        super().__init__()
        self.heads = heads
        self.in_proj_weight = nn.Parameter(torch.empty(3 * width, width))
        self.in_proj_bias = nn.Parameter(torch.zeros(3 * width))
        self.out_proj = nn.Linear(width, width)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, n, w = x.shape
        qkv = F.linear(x, self.in_proj_weight, self.in_proj_bias)
        q, k, v = qkv.view(b, n, 3, self.heads, w // self.heads).permute(2, 0, 3, 1, 4).unbind(0)
        out = F.scaled_dot_product_attention(q, k, v, is_causal=True)
        return self.out_proj(out.transpose(1, 2).reshape(b, n, w))


class ClipMLP(nn.Module):
    def __init__(self, width: int) -> None:
        super().__init__()
        self.c_fc = nn.Linear(width, 4 * width)
        self.c_proj = nn.Linear(4 * width, width)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = self.c_fc(x)
        return self.c_proj(h * torch.sigmoid(1.702 * h))  # QuickGELU, as in OpenAI's CLIP


class ResidualAttentionBlock(nn.Module):
    def __init__(self, width: int, heads: int) -> None:
        super().__init__()
        self.attn = CausalSelfAttention(width, heads)
        self.ln_1 = nn.LayerNorm(width)
        self.mlp = ClipMLP(width)
        self.ln_2 = nn.LayerNorm(width)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x + self.attn(self.ln_1(x))
        return x + self.mlp(self.ln_2(x))


class ClipTransformer(nn.Module):
    def __init__(self, width: int, layers: int, heads: int) -> None:
        super().__init__()
        self.resblocks = nn.Sequential(
            *(ResidualAttentionBlock(width, heads) for _ in range(layers))
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.resblocks(x)


# The key prefixes of CLIP's text tower in OpenAI's state_dict; other keys (visual.*,
# logit_scale, ...) of a full CLIP file are not ours and are skipped.
TEXT_PREFIXES = (
    "token_embedding.",
    "positional_embedding",
    "transformer.",
    "ln_final.",
    "text_projection",
)


class ClipTextTower(nn.Module):
    """OpenAI CLIP's ``encode_text``: token ids (B, context) int64 -> (B, embed_dim), the
    final-norm feature at the end-of-text token (the largest id) times text_projection."""

    def __init__(self, cfg: ClipTextConfig) -> None:
        super().__init__()
        self.token_embedding = nn.Embedding(cfg.vocab_size, cfg.width)
        self.positional_embedding = nn.Parameter(torch.empty(cfg.context, cfg.width))
        self.transformer = ClipTransformer(cfg.width, cfg.layers, cfg.heads)
        self.ln_final = nn.LayerNorm(cfg.width)
        self.text_projection = nn.Parameter(torch.empty(cfg.width, cfg.embed_dim))
        self._init(cfg)

    def _init(self, cfg: ClipTextConfig) -> None:
        """OpenAI's ``initialize_parameters`` for the text side."""
        w = cfg.width
        nn.init.normal_(self.token_embedding.weight, std=0.02)
        nn.init.normal_(self.positional_embedding, std=0.01)
        for block in self.transformer.resblocks:
            assert isinstance(block, ResidualAttentionBlock)
            nn.init.normal_(block.attn.in_proj_weight, std=w**-0.5)
            nn.init.normal_(block.attn.out_proj.weight, std=w**-0.5 * (2 * cfg.layers) ** -0.5)
            nn.init.normal_(block.mlp.c_fc.weight, std=(2 * w) ** -0.5)
            nn.init.normal_(block.mlp.c_proj.weight, std=w**-0.5 * (2 * cfg.layers) ** -0.5)
        nn.init.normal_(self.text_projection, std=w**-0.5)

    def forward(self, ids: torch.Tensor) -> torch.Tensor:
        x = self.token_embedding(ids) + self.positional_embedding  # (B, L, W)
        x = self.ln_final(self.transformer(x))
        eot = ids.argmax(dim=-1)  # the first largest id: the end-of-text token
        pooled = torch.gather(x, 1, eot[:, None, None].expand(-1, 1, x.shape[-1]))[:, 0]
        return pooled @ self.text_projection

    def load_openai(self, file: Path) -> None:
        """Strictly load OpenAI-named text weights from a safetensors file (never pickle)."""
        weights = load_tensors(file)
        expected = self.state_dict()
        theirs = sorted(k for k in weights if k.startswith(TEXT_PREFIXES))
        missing = [k for k in expected if k not in weights]
        unexpected = [k for k in theirs if k not in expected]
        if missing or unexpected:
            key, what = (missing[0], "is missing") if missing else (unexpected[0], "is unexpected")
            raise CheckpointError(
                f"{file}: CLIP text weight {key!r} {what} ({len(missing)} missing, "
                f"{len(unexpected)} unexpected): the file does not match the clip config's "
                "layers/width/heads/context/vocab_size/embed_dim"
            )
        for key, target in expected.items():
            if tuple(weights[key].shape) != tuple(target.shape):
                raise CheckpointError(
                    f"{file}: CLIP text weight {key!r} has shape {list(weights[key].shape)}, the "
                    f"clip config expects {list(target.shape)}"
                )
        self.load_state_dict(
            {k: torch.from_numpy(np.array(weights[k], np.float32)) for k in expected}
        )


class ClipText(LanguageEncoder):
    """The frozen CLIP text tower, then a trained Linear(embed_dim, D).

    ``embed_instructions`` (the training path) keeps the tower's features of each
    instruction: the tower is frozen, so they cannot change while the projection trains, and
    a training step asks for the same few instructions again (ViT-B/32's tower on 10
    instructions costs 1.7 s on one CPU thread, several times the rest of a state policy's
    step). Loading weights or moving the module forgets them. ``embed`` (export, serving)
    always runs the tower; the serving engine caches its embeddings itself.
    """

    def __init__(self, cfg: ClipTextConfig, spec: PolicySpec, dim: int, obs_history: int) -> None:
        super().__init__(cfg)
        self.weights = None if cfg.weights is None else Path(cfg.weights)
        self.tower = ClipTextTower(cfg).requires_grad_(False)
        self.proj = nn.Linear(cfg.embed_dim, dim)
        self._features: dict[str, torch.Tensor] = {}  # instruction -> tower output (embed_dim,)
        self.register_load_state_dict_post_hook(lambda module, _keys: module._features.clear())

    def load_pretrained(self) -> None:
        if self.weights is not None:
            self.tower.load_openai(self.weights)
            self._features.clear()

    def _apply(self, fn: Callable[[torch.Tensor], torch.Tensor], recurse: bool = True) -> ClipText:
        self._features.clear()  # .to(device) / .double(): the kept features would be stale
        return super()._apply(fn, recurse)

    def embed(self, ids: torch.Tensor) -> torch.Tensor:
        with torch.no_grad():  # frozen: no activations kept for a backward pass
            features = self.tower(ids)
        return self.proj(features)

    def embed_instructions(self, instructions: Sequence[str]) -> torch.Tensor:
        missing = [t for t in dict.fromkeys(instructions) if t not in self._features]
        if missing:
            if len(self._features) + len(missing) > DEFAULT_INSTRUCTION_CACHE:
                self._features.clear()  # any text is an instruction: bound what is kept
            ids = torch.from_numpy(self.tokenizer.ids(missing)).to(self.proj.weight.device)
            with torch.no_grad():
                self._features.update(zip(missing, self.tower(ids), strict=True))
        return self.proj(torch.stack([self._features[t] for t in instructions]))

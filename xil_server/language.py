"""Instructions -> token ids -> embeddings, the same for every runtime. Imports no torch.

A language encoder is split at its embedding (B, D): ``token ids -> embedding`` depends only
on the instruction, so it runs once per distinct instruction (cached by
:class:`InstructionEmbeddings`), outside the encode graph, which takes the embedding as one
more input named :data:`LANGUAGE_KEY`. Tokenizing is numpy/Python here, so the torch policy,
the exporter and the torch-free ONNX runtime read an instruction identically.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from xil_server.checkpoint import CheckpointError
from xil_server.config import BYTE_VOCAB, ClipTextConfig, LanguageConfig, TaskEmbeddingConfig

# The encode graph's input (and the policy's obs key) carrying the language embedding (B, D).
LANGUAGE_KEY = "language_embedding"
# Instructions the exporter, the parity check and the server's warm-up use for CLIP models.
CLIP_EXAMPLES = ("pick up the cube", "open the door", "stack the red block on the green one")


class InstructionError(ValueError):
    """An instruction this model cannot take; the message says what it accepts."""


class TaskTable:
    """Known instructions -> row ids (B,) int64 of the learned table."""

    def __init__(self, cfg: TaskEmbeddingConfig) -> None:
        self.instructions = cfg.instructions
        self.index = {text: i for i, text in enumerate(cfg.instructions)}

    def check(self, instruction: str) -> None:
        if instruction in self.index:
            return
        known = ", ".join(map(repr, self.instructions))
        if not instruction:
            raise InstructionError(
                f"this model is language-conditioned (task_embedding): send one of its "
                f"instructions: {known}"
            )
        raise InstructionError(
            f"instruction {instruction!r} is not in this model's task table; it knows: {known}"
        )

    def ids(self, instructions: Sequence[str]) -> np.ndarray:
        for text in instructions:
            self.check(text)
        return np.array([self.index[t] for t in instructions], dtype=np.int64)


class ClipTokenizer:
    """Text -> (B, context) int64 as OpenAI's ``clip.tokenize``: start-of-text, the tokens,
    end-of-text, zero padding. The tower pools at the largest id (the EOT token in CLIP's
    vocabulary, and in the byte-level fallback's: 0 pad, 1..256 bytes, 257 SOT, 258 EOT)."""

    def __init__(self, cfg: ClipTextConfig) -> None:
        self.context = cfg.context
        self._encode: Callable[[str], list[int]]
        if cfg.tokenizer is None:
            self._encode = lambda text: [
                BYTE_VOCAB - 2,
                *(b + 1 for b in text.encode()),
                BYTE_VOCAB - 1,
            ]
        else:
            self._encode = _hf_tokenizer(Path(cfg.tokenizer))

    def check(self, instruction: str) -> None:
        self._tokens(instruction)

    def _tokens(self, instruction: str) -> list[int]:
        if not instruction:
            raise InstructionError("this model is language-conditioned (clip): send an instruction")
        tokens = self._encode(instruction)
        if len(tokens) > self.context:
            # Refused rather than cut (OpenAI's default too): a cut instruction means less.
            raise InstructionError(
                f"instruction {instruction[:60]!r} is {len(tokens)} tokens with start and end "
                f"of text; this model reads at most {self.context}"
            )
        return tokens

    def ids(self, instructions: Sequence[str]) -> np.ndarray:
        out = np.zeros((len(instructions), self.context), dtype=np.int64)
        for row, text in enumerate(instructions):
            tokens = self._tokens(text)
            out[row, : len(tokens)] = tokens
        return out


def _hf_tokenizer(file: Path) -> Callable[[str], list[int]]:
    """A local ``tokenizer.json`` (CLIP's adds SOT/EOT itself). Never downloads. A missing
    file or package is a CheckpointError: it is a model file that cannot be loaded."""
    try:
        from tokenizers import Tokenizer
    except ImportError:
        raise CheckpointError(
            f"clip tokenizer {file} needs the tokenizers package "
            "(pip install 'xil-server[language]')"
        ) from None
    if not file.is_file():
        raise CheckpointError(f"clip tokenizer {file}: no such file")
    tokenizer: Any = Tokenizer.from_file(str(file))
    tokenizer.no_padding()
    tokenizer.no_truncation()  # ClipTokenizer refuses over-long instructions itself
    return lambda text: list(tokenizer.encode(text).ids)


def instruction_tokenizer(cfg: LanguageConfig) -> TaskTable | ClipTokenizer:
    return TaskTable(cfg) if isinstance(cfg, TaskEmbeddingConfig) else ClipTokenizer(cfg)


def example_instructions(cfg: LanguageConfig, n: int) -> list[str]:
    """``n`` valid instructions, cycling over the task table or a few CLIP examples."""
    pool = cfg.instructions if isinstance(cfg, TaskEmbeddingConfig) else CLIP_EXAMPLES
    return [pool[i % len(pool)] for i in range(n)]


DEFAULT_INSTRUCTION_CACHE = 1024  # distinct instructions kept per model (ServerConfig's default)


class InstructionEmbeddings:
    """instruction -> embedding (D,), computed with ``embed`` (token ids (B, ...) ->
    (B, D) float32) once per distinct instruction; beyond ``capacity`` distinct
    instructions the least recently used is forgotten (CLIP takes any text: the cache must
    not grow with every client's typo). Thread-safe."""

    def __init__(
        self,
        cfg: LanguageConfig,
        embed: Callable[[np.ndarray], np.ndarray],
        capacity: int = DEFAULT_INSTRUCTION_CACHE,
    ) -> None:
        self.tokenizer = instruction_tokenizer(cfg)
        self.embed = embed
        self.capacity = capacity
        self._cache: OrderedDict[str, np.ndarray] = OrderedDict()
        self._lock = threading.Lock()

    def check(self, instruction: str) -> None:
        """Raises :class:`InstructionError` for an instruction this model cannot take."""
        with self._lock:
            if instruction in self._cache:
                return
        self.tokenizer.check(instruction)

    def __call__(self, instructions: Sequence[str]) -> np.ndarray:
        """B instructions -> (B, D) float32."""
        # One lock throughout: a model's requests run on one batching thread anyway, and a
        # concurrent eviction could otherwise drop a row between computing and reading it.
        with self._lock:
            missing = [t for t in dict.fromkeys(instructions) if t not in self._cache]
            if missing:
                computed = self.embed(self.tokenizer.ids(missing))
                for text, row in zip(missing, computed, strict=True):
                    self._cache[text] = np.asarray(row, dtype=np.float32)
            rows = []
            for text in instructions:
                self._cache.move_to_end(text)
                rows.append(self._cache[text])
            while len(self._cache) > self.capacity:
                self._cache.popitem(last=False)
        return np.stack(rows)

"""Per-stream robot sessions: the server-side observation history of one episode."""

from __future__ import annotations

from collections import deque

import numpy as np

from xil.v1 import policy_pb2 as pb


class Session:
    """History of the last ``history`` frames; a reset clears it. One per stream, so an
    episode reset can never touch another client's session."""

    def __init__(self, history: int) -> None:
        self.frames: deque[dict[str, np.ndarray]] = deque(maxlen=history)
        self.history = history
        self.frame_index = -1
        self.instruction = ""
        self.options = pb.RequestOptions()
        self.rng = np.random.default_rng()

    def reset(self, instruction: str, options: pb.RequestOptions) -> None:
        self.frames.clear()
        self.frame_index = -1
        self.instruction = instruction
        self.options = options
        # A seeded episode draws its chunks' noise from one generator: reproducible episodes.
        self.rng = np.random.default_rng(options.seed if options.HasField("seed") else None)

    def append(self, frame: dict[str, np.ndarray]) -> None:
        self.frames.append(frame)
        self.frame_index += 1

    def window(self) -> dict[str, np.ndarray]:
        """(1, T, *frame) per key; before T frames exist, the first frame is repeated."""
        frames = list(self.frames)
        frames = [frames[0]] * (self.history - len(frames)) + frames
        return {key: np.stack([f[key] for f in frames])[None] for key in frames[0]}

    def merged_options(
        self, frame_options: pb.RequestOptions
    ) -> tuple[int | None, np.random.Generator]:
        """Steps and generator for one chunk: the frame's options override the episode's."""
        steps = None
        for opts in (self.options, frame_options):
            if opts.HasField("denoising_steps"):
                steps = opts.denoising_steps
        if frame_options.HasField("seed"):
            return steps, np.random.default_rng(frame_options.seed)
        return steps, self.rng

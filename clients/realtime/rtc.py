"""``rtc``: real-time chunking (Black, Galliker, Levine 2025) with the server inpainting. After
at least ``s`` actions of the current chunk executed (``rtc_horizon``, default half the chunk,
and never fewer than the expected delay d), the observation goes to the server with the prefix
that will still execute from the current chunk (the queue: row 0 is the new chunk's index 0),
d = the expected delay in control periods and s = the actions executed of the current chunk.
The server freezes the first d actions to the prefix and guides (or, ``hard``, overwrites) the
overlap, so the splice at index d is smooth; the arriving chunk replaces the queue from there.

d is the clock's estimate from the delays of past requests (``clients.realtime.loop.Clock``),
not the next request's own latency, which a robot cannot know. When d exceeds the actions a
chunk executes (H: the model's chunk, or ``--execute``'s), no count of executed actions
reaches it: the request is then made as soon as the queue is dry (nothing in flight), without
a prefix, and counted (``delay_beyond_chunk_requests``). An earlier request would arrive after
the queue ran dry anyway, its chunk usable only from the index the queue had reached, so it
would re-plan actions that execute from the old chunk and leave the robot no fewer holds.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from clients.client import RtcPrefix
from clients.realtime.base import Now, QueueStrategy, RealtimeOptions, Server

# The per-episode count of requests made with the expected delay beyond the chunk.
BEYOND = "delay_beyond_chunk_requests"


class RtcStrategy(QueueStrategy):
    name = "rtc"

    def __init__(self, options: RealtimeOptions, chunk_length: int, action_dim: int) -> None:
        super().__init__(options, chunk_length, action_dim)
        if options.rtc_horizon > chunk_length:
            raise ValueError(
                f"--rtc-horizon {options.rtc_horizon} exceeds the {chunk_length} actions each "
                "chunk executes (the model's chunk length, or --execute where given): a request "
                f"waits for s executed actions of a chunk, so none would ever be made; expected "
                f"0 (half the chunk) to {chunk_length}"
            )
        self.beyond = 0  # requests with the expected delay beyond the chunk

    def min_horizon(self) -> int:
        return self.options.rtc_horizon or max(1, self.chunk_length // 2)

    def wants_request(self, now: Now) -> bool:
        executed = self.chunk_length - len(self.queue)
        # Beyond the chunk no count of executed actions reaches d: request once dry.
        wanted = min(max(self.min_horizon(), now.expected_delay), self.chunk_length)
        return now.in_flight == 0 and executed >= wanted

    def counters(self) -> dict[str, int]:
        return {BEYOND: self.beyond}

    def prefix(self, now: Now, model_chunk: int) -> RtcPrefix | None:
        """The RtcPrefix of a request now; None with an empty queue (a plain request).
        ``model_chunk``: the model's H (``chunk_length`` may be ``--execute``'s, shorter)."""
        if not self.queue:
            return None
        actions = np.stack(list(self.queue)).astype(np.float32)  # (n, action_dim)
        n = len(actions)
        delay = min(now.expected_delay, n)  # the frozen actions must come from the prefix
        # s with H - s = n: the free tail starts where the prefix ends. The request rule makes
        # chunk_length - n >= expected delay (a queue is left only when d fits), so
        # d <= s <= H.
        horizon = model_chunk - n
        return RtcPrefix(
            actions=actions, delay=delay, horizon=horizon, method=self.options.rtc_method
        )

    def request(self, obs: dict[str, np.ndarray], now: Now, server: Server) -> list[np.ndarray]:
        if now.expected_delay > self.chunk_length:  # made once the queue was dry
            self.beyond += 1
        return [server.chunk(obs, prefix=self.prefix(now, server.chunk_length))]

    def deliver(self, chunks: Sequence[np.ndarray], executed: int) -> None:
        self.replace(chunks[0], executed)

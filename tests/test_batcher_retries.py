"""A failed batch is retried row by row (docs/operations.md): the bad row fails alone, and
every other row gets exactly what its seed gets alone, even where the failure came after the
batch had drawn its noise (the device loop draws a whole plan's noise up front; a device error
surfaces at the copy back). Each row's generator is rewound to where it was before the batch,
not drawn from a second time."""

from __future__ import annotations

import threading
from pathlib import Path
from typing import Any

import grpc
import numpy as np
import pytest

from clients.client import PolicyClient, PolicyError
from tests.conftest import SPEC, observation
from tests.test_step_batching import RowWise, queue_together
from xil_server.runtime.engine import load_engine
from xil_server.serving.batcher import MODES
from xil_server.serving.config import ServerConfig
from xil_server.serving.server import PolicyServer

BAD_HINGE = 1234.5  # a row the injected fault refuses
# What each mode runs on a batch's new rows, all their noise drawn by the time it returns:
# request mode the whole plan (predict), step mode a boarding (the rows' z_0).
BATCH_CALL = {"request": "predict", "step": "board"}


@pytest.mark.parametrize("mode", MODES)
def test_one_bad_row_fails_alone_and_the_others_keep_their_noise(
    tiny_model: Path, mode: str
) -> None:
    engine = load_engine(tiny_model)
    name = BATCH_CALL[mode]
    real = getattr(engine, name)
    sizes: list[int] = []

    def picky(obs: Any, *args: Any, **kwargs: Any) -> Any:  # fails any batch holding the row
        sizes.append(len(obs["hinge"]))
        out = real(obs, *args, **kwargs)  # the batch's noise is drawn
        if (obs["hinge"] == BAD_HINGE).any():
            raise ValueError("injected: this row cannot be run")
        return out

    server = PolicyServer({"tiny": engine}, ServerConfig(port=0, batching={"mode": mode})).start()
    batcher = server.models["tiny"].batcher
    bad = observation(SPEC, (2,))
    bad["hinge"] = np.full(2, BAD_HINGE, np.float32)
    good = observation(SPEC, (2,))
    results: dict[int, Any] = {}
    try:
        setattr(engine, name, picky)
        with PolicyClient(server.target, timeout_s=30) as client, RowWise(engine):

            def call(i: int) -> None:
                try:
                    results[i] = client.predict(bad if i == 0 else good, seed=i).actions
                except PolicyError as err:
                    results[i] = err

            queue_together(batcher, [threading.Thread(target=call, args=(i,)) for i in range(4)])
    finally:
        setattr(engine, name, real)
        server.stop()
    assert sizes[0] == 4  # the bad row was batched with the good ones
    assert isinstance(results[0], PolicyError) and results[0].code == grpc.StatusCode.INTERNAL
    assert "injected" in results[0].message
    window = {k: v[None] for k, v in good.items()}
    for i in (1, 2, 3):
        assert isinstance(results[i], np.ndarray), results[i]
        alone = engine.predict(window, None, [np.random.default_rng(i)]).actions[0]
        np.testing.assert_array_equal(results[i], alone, err_msg=f"seed {i}")

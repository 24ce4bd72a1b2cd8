"""Send one ``Predict`` to a running server (zeros for every declared observation) and print
one JSON line: the runtime, the chunk shape and whether it is (chunk_length, action_dim).

    .venv/bin/python scripts/container/smoke_predict.py 127.0.0.1:50051

Runs on the host with the repository's client library (``clients``); exits 1 on a mismatch.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))  # the repository root

from clients import PolicyClient


def main(argv: list[str]) -> int:
    address = argv[1] if len(argv) > 1 else "127.0.0.1:50051"
    with PolicyClient(address) as client:
        info = client.info
        obs = {o.name: np.zeros(tuple(o.shape), o.dtype) for o in info.observations}
        chunk = client.predict(obs, seed=0)
    expected = (info.chunk_length, info.action_dim)
    ok = tuple(chunk.actions.shape) == expected and bool(np.isfinite(chunk.actions).all())
    print(
        json.dumps(
            {
                "model": info.model,
                "runtime": info.runtime,
                "shape": list(chunk.actions.shape),
                "expected_shape": list(expected),
                "inference_ms": round(chunk.inference_ms, 2),
                "ok": ok,
            }
        )
    )
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv))

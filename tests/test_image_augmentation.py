"""Random-shift augmentation of the ResNet encoder: a random crop of the edge-padded image
that keeps its size, in training only."""

from __future__ import annotations

import torch
import torch.nn.functional as F

from tests.conftest import VISION_SPEC, observation, tiny_config
from xil_server.encoders.resnet import random_shift
from xil_server.policy import Policy


def test_random_shift_is_a_crop_of_the_padded_image() -> None:
    torch.manual_seed(0)
    x = torch.rand(16, 3, 9, 7)
    out = random_shift(x, 2)
    padded = F.pad(x, (2, 2, 2, 2), mode="replicate")
    for i in range(len(x)):
        crops = [padded[i, :, r : r + 9, c : c + 7] for r in range(5) for c in range(5)]
        assert any(torch.equal(out[i], crop) for crop in crops), i
    assert len({tuple(out[i].flatten()[:5].tolist()) for i in range(16)}) > 1  # per image
    assert torch.equal(random_shift(x, 0), x)


def test_crop_pad_changes_training_only() -> None:
    def policy(crop_pad: int) -> Policy:
        torch.manual_seed(0)
        encoders = [{"type": "resnet", "keys": ["agentview", "wrist"], "crop_pad": crop_pad}]
        return Policy(tiny_config(encoders=encoders), VISION_SPEC)

    plain, shifted = policy(0), policy(4)
    obs = {k: torch.from_numpy(v) for k, v in observation(VISION_SPEC, (2, 2)).items()}
    plain.eval(), shifted.eval()
    with torch.no_grad():
        torch.testing.assert_close(shifted.encode(obs), plain.encode(obs), rtol=0, atol=0)
        shifted.train()
        assert not torch.allclose(shifted.encode(obs), plain.encode(obs))

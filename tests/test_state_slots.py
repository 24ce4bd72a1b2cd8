"""The state encoder's slot mode (``slot_width``): one token per slot, the same MLP for every
slot, plus the slot's learned embedding; pinned against the MLP applied slot by slot."""

from __future__ import annotations

import pytest
import torch

from xil_server.config import ObservationSpec, PolicySpec, StateEncoderConfig
from xil_server.encoders.state import StateEncoder

SPEC = PolicySpec(
    observations=(
        ObservationSpec(name="objects", shape=(6,)),
        ObservationSpec(name="more", shape=(3,)),
    ),
    action_dim=2,
)


def test_each_slot_is_the_shared_mlp_of_its_values_plus_its_embedding() -> None:
    torch.manual_seed(0)
    cfg = StateEncoderConfig(keys=("objects", "more"), hidden_dim=16, slot_width=3)
    enc = StateEncoder(cfg, SPEC, dim=8, obs_history=2)
    assert (enc.n_slots, enc.n_tokens) == (3, 6)
    obs = {"objects": torch.randn(4, 2, 6), "more": torch.randn(4, 2, 3)}
    tokens = enc(obs)
    assert tokens.shape == (4, 6, 8)
    flat = torch.cat([obs["objects"], obs["more"]], dim=-1)  # (B, T, 9)
    for t in range(2):
        for s in range(3):
            expected = enc.net(flat[:, t, 3 * s : 3 * s + 3]) + enc.slot_embedding[s]
            torch.testing.assert_close(tokens[:, 3 * t + s], expected)


def test_swapping_two_slots_swaps_their_tokens_but_for_the_embedding() -> None:
    torch.manual_seed(1)
    enc = StateEncoder(StateEncoderConfig(keys=("objects",), slot_width=2), SPEC, 8, 1)
    x = torch.randn(1, 1, 6)
    swapped = x[..., [2, 3, 0, 1, 4, 5]]
    a, b = enc({"objects": x}), enc({"objects": swapped})
    assert enc.slot_embedding is not None
    emb = enc.slot_embedding
    torch.testing.assert_close(a[0, 0] - emb[0], b[0, 1] - emb[1])
    torch.testing.assert_close(a[0, 2], b[0, 2])


def test_values_that_are_not_whole_slots_are_refused_by_name() -> None:
    with pytest.raises(
        ValueError, match="objects, more: 9 values are not whole slots of slot_width 4"
    ):
        StateEncoder(StateEncoderConfig(keys=("objects", "more"), slot_width=4), SPEC, 8, 1)


def test_without_slot_width_the_state_is_one_token_per_frame() -> None:
    enc = StateEncoder(StateEncoderConfig(keys=("objects", "more")), SPEC, 8, 2)
    assert enc.n_tokens == 2 and enc.slot_embedding is None
    assert enc({"objects": torch.randn(3, 2, 6), "more": torch.randn(3, 2, 3)}).shape == (3, 2, 8)

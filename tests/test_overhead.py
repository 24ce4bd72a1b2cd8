"""What the service adds to a prediction, made cheaper (docs/performance.md): the checks of a
request's values run over all keys at once (and refuse exactly what the key-by-key checks
refuse, with their messages), integer keys whose dtype cannot leave their bounds skip the
range check, the client fills its request in place from the contract it read once, and
the server times each call's receive and handler phases."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from clients.client import PolicyClient, request_options
from tests.conftest import SPEC, VISION_SPEC, observation
from xil import tensors
from xil.v1 import policy_pb2 as pb
from xil_server.normalization import Affine
from xil_server.runtime.engine import load_engine
from xil_server.serving.config import ServerConfig
from xil_server.serving.server import PolicyServer
from xil_server.serving.validation import (
    MAX_NORMALIZED,
    RequestError,
    _checks,
    decode_frame,
    decode_window,
)

BOUNDS = {
    "eef_pos": Affine(
        np.array([1.0, -2.0, 0.5], np.float32), np.array([0.5, 3.0, 2.0], np.float32)
    ),
    "hinge": Affine(np.array(0.25, np.float32), np.array(0.1, np.float32)),
}  # "gripper" has none: it is only checked to be finite


def key_by_key(received: dict[str, np.ndarray], bounds: dict[str, Affine]) -> str | None:
    """The reference: each key in spec order, finite then within MAX_NORMALIZED (float64),
    the first refusal's key, or None."""
    for o in SPEC.observations:
        array = np.asarray(received[o.name], np.float64)
        if not np.isfinite(array).all():
            return f"observation {o.name!r} contains NaN or infinite values"
        b = bounds.get(o.name)
        if b is not None and array.size:
            shift, scale = np.float64(b.shift), np.float64(b.scale)
            if np.abs((array - shift) / scale).max() > MAX_NORMALIZED:
                return f"observation {o.name!r} has a value"
    return None


def test_joint_value_checks_refuse_what_key_by_key_checks_refuse() -> None:
    """Random requests, some values spoiled (NaN, infinities, values just beyond or within
    the bound): accepted exactly when the reference accepts, refused naming the same key and
    problem, the accepted arrays the ones sent; Predict windows (history 2) and frames."""
    rng = np.random.default_rng(0)
    spoilers = [np.nan, np.inf, -np.inf, 1.0001e4, -1.0001e4, 0.9999e4]
    for trial in range(300):
        history = (2,) if trial % 2 else ()
        sent = observation(SPEC, history, seed=trial)
        for _ in range(rng.integers(0, 3)):
            name = SPEC.observations[rng.integers(0, 3)].name
            flat = sent[name].reshape(-1)
            b = BOUNDS.get(name)
            value = spoilers[rng.integers(0, len(spoilers))]
            i = rng.integers(0, flat.size)
            centre = float(np.ravel(b.shift)[i % np.size(b.shift)]) if b else 0.0
            spread = float(np.ravel(b.scale)[i % np.size(b.scale)]) if b else 1.0
            flat[i] = np.float32(centre + value * spread)
        wire = {k: tensors.encode(v) for k, v in sent.items()}
        expected = key_by_key(sent, BOUNDS)
        try:
            if history:
                out = decode_window(wire, SPEC, 2, 1 << 20, BOUNDS)
                got = {k: v[0] for k, v in out.items()}
            else:
                got = decode_frame(wire, SPEC, 1 << 20, BOUNDS)
        except RequestError as err:
            assert expected is not None, f"trial {trial}: refused {err.message}"
            assert err.message.startswith(expected), (err.message, expected)
            continue
        assert expected is None, f"trial {trial}: accepted, expected {expected}"
        for k, v in sent.items():
            np.testing.assert_array_equal(got[k], v)


def test_a_badly_shaped_key_comes_after_the_values_of_the_keys_before_it() -> None:
    """A request with two problems gets the first one in spec order, as checked key by key:
    a NaN in an earlier key before a wrong shape of a later one, and a wrong shape before a
    later key's NaN."""
    sent = observation(SPEC)
    sent["eef_pos"][0] = np.nan
    wire = {k: tensors.encode(v) for k, v in sent.items()}
    wire["hinge"] = tensors.encode(np.zeros(2, np.float32))
    with pytest.raises(RequestError, match="'eef_pos' contains NaN"):
        decode_frame(wire, SPEC, 1 << 20, BOUNDS)
    sent = observation(SPEC)
    sent["hinge"] = np.float32(np.nan)
    wire = {k: tensors.encode(v) for k, v in sent.items()}
    wire["eef_pos"] = tensors.encode(np.zeros(4, np.float32))
    with pytest.raises(RequestError, match="'eef_pos' has shape"):
        decode_frame(wire, SPEC, 1 << 20, BOUNDS)


def test_the_joint_bounds_are_the_per_key_bounds_worked_out_once() -> None:
    checks = _checks(SPEC, BOUNDS)
    assert _checks(SPEC, BOUNDS) is checks
    shift, scale = checks.flat((2,))
    assert checks.flat((2,))[0] is shift
    # eef_pos (2, 3), gripper (2, 2) finite only (shift 0, scale inf), hinge (2,)
    np.testing.assert_array_equal(shift, [1, -2, 0.5, 1, -2, 0.5, 0, 0, 0, 0, 0.25, 0.25])
    np.testing.assert_array_equal(
        scale, np.array([0.5, 3, 2, 0.5, 3, 2, *[np.inf] * 4, 0.1, 0.1], np.float32)
    )


def test_integer_keys_whose_dtype_stays_within_their_bounds_skip_the_range_check() -> None:
    """uint8 images normalized to [-1, 1]: no uint8 value can leave the bound, so the key
    is not value-checked at all; with a scale so small that 255 is beyond it, it is, and
    such a value is refused as before."""
    cams = [o for o in VISION_SPEC.observations if o.dtype == "uint8"]
    assert cams
    wide = {
        o.name: Affine(np.full(3, 127.5, np.float32), np.full(3, 127.5, np.float32)) for o in cams
    }
    checks = _checks(VISION_SPEC, wide)
    names = [VISION_SPEC.observations[i].name for i in checks.checked]
    assert not set(names) & {o.name for o in cams}
    assert set(names) == {o.name for o in VISION_SPEC.observations if o.dtype != "uint8"}
    narrow = dict(wide)
    narrow[cams[0].name] = Affine(np.zeros(3, np.float32), np.full(3, 0.01, np.float32))
    checks = _checks(VISION_SPEC, narrow)
    assert VISION_SPEC.observations.index(cams[0]) in checks.checked
    sent = observation(VISION_SPEC)
    wire = {k: tensors.encode(v) for k, v in sent.items()}
    decode_frame(wire, VISION_SPEC, 1 << 22, wide)
    sent[cams[0].name][...] = 0
    sent[cams[0].name][0, 0, 0] = 101  # 101 / 0.01 = 1.01e4: beyond the bound
    wire = {k: tensors.encode(v) for k, v in sent.items()}
    with pytest.raises(RequestError, match=f"{cams[0].name!r} has a value 1.01e"):
        decode_frame(wire, VISION_SPEC, 1 << 22, narrow)


def test_fill_writes_what_encode_did_for_any_layout_and_byte_order() -> None:
    array = np.arange(24, dtype=np.float32).reshape(2, 3, 4)
    for variant in (
        array,
        array.transpose(2, 0, 1),
        array[:, ::2],
        array.astype(">f4"),
        np.float32(3),
    ):
        msg = pb.PredictRequest().observations["k"]
        tensors.fill(msg, variant)
        np.testing.assert_array_equal(tensors.decode(msg), np.asarray(variant))
        assert msg == tensors.encode(variant)
        assert msg.dtype == "float32"
    with pytest.raises(tensors.TensorError, match="complex64 cannot be sent"):
        tensors.fill(pb.Tensor(), np.zeros(2, np.complex64))


def test_the_client_builds_its_request_in_place_from_the_contract_read_once() -> None:
    info = pb.PolicyInfo(
        observations=[
            pb.TensorSpec(name=o.name, dtype=o.dtype, shape=o.shape) for o in SPEC.observations
        ]
    )
    client = PolicyClient("127.0.0.1:1")  # never connects: the contract is given
    try:
        client._info = info
        frame = {k: v.astype(np.float64) for k, v in observation(SPEC, (2,)).items()}
        request = client.request({**frame, "extra": np.zeros(1)}, request_options(3, 7, ""))
        # What the client sent before, built from fresh messages.
        expected = pb.PredictRequest(
            observations={k: tensors.encode(v.astype(np.float32)) for k, v in frame.items()},
            options=pb.RequestOptions(denoising_steps=3, seed=7),
        )
        assert request == expected
        client._info = pb.PolicyInfo()  # read once: a later request still knows the keys
        assert client.request(frame, pb.RequestOptions()).observations == expected.observations
        with pytest.raises(KeyError, match="'hinge' needed by the policy is missing"):
            client.request({k: v for k, v in frame.items() if k != "hinge"}, pb.RequestOptions())
    finally:
        client.close()


def call_phase(server: PolicyServer, method: str, phase: str) -> tuple[float, float]:
    """(sum of seconds, count) of xil_call_phase_seconds{method, phase}."""
    child = server.metrics.calls.labels(method, phase)
    return child._sum.get(), sum(b.get() for b in child._buckets)


def test_each_call_s_receive_and_handler_time_are_counted_per_method(tiny_model: Path) -> None:
    server = PolicyServer({"tiny": load_engine(tiny_model)}, ServerConfig(port=0)).start()
    inference = server.metrics.latency.labels("tiny", "inference")._sum
    try:
        warm_up = inference.get()
        with PolicyClient(server.target, timeout_s=30) as client:
            assert client.info.model == "tiny"  # GetPolicyInfo
            for seed in range(3):
                client.predict(observation(SPEC, (2,)), steps=2, seed=seed)
        receive, n_receive = call_phase(server, "Predict", "receive")
        handler, n_handler = call_phase(server, "Predict", "handler")
        assert n_receive == n_handler == 3
        # The handler holds the receive and the model call (and more), one after the other.
        assert handler > receive + (inference.get() - warm_up)
        assert call_phase(server, "GetPolicyInfo", "handler")[1] == 1
        assert call_phase(server, "ListPolicies", "handler")[1] == 0
    finally:
        server.stop()

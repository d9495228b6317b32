"""The server's messages: arrays round-trip exactly as raw bytes, any bytes at
all are refused with a field named (never run), and the schema names the field
it refuses."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from infuser.deploy.protocol import ProtocolError, check_request, pack, unpack

DTYPES = st.sampled_from(["uint8", "int32", "int64", "float32", "float64"])


@settings(max_examples=100, deadline=None)
@given(hnp.arrays(DTYPES, hnp.array_shapes(max_dims=3, max_side=5)), st.floats(0, 1e6))
def test_arrays_and_stamps_round_trip_exactly(a, t):
    got = unpack(pack({"type": "image", "t": t, "pixels": a}))
    assert got["t"] == t and got["pixels"].dtype == a.dtype
    np.testing.assert_array_equal(got["pixels"], a)


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=300))
def test_any_bytes_are_a_message_or_refused_by_field(raw):
    try:
        unpack(raw)
    except ProtocolError as e:
        assert e.field in ("message", "dtype", "shape", "data")


def test_an_object_array_can_never_be_sent_or_built():
    with pytest.raises(TypeError):
        pack({"x": np.array([object()])})
    forged = pack(
        {"x": {"__nd__": True, "dtype": "object", "shape": [1], "data": b"0"}}
    )
    with pytest.raises(ProtocolError) as e:
        unpack(forged)
    assert e.value.field == "dtype"


@pytest.mark.parametrize(
    "message, field",
    [
        ({}, "type"),
        ({"type": "sensor", "t": 0.0}, "x"),
        ({"type": "sensor", "t": True, "x": np.zeros(3)}, "t"),
        ({"type": "sensor", "t": np.zeros(2), "x": np.zeros(3)}, "t"),
        ({"type": "sensor", "t": 0.0, "x": np.zeros((2, 3))}, "x"),
        ({"type": "image", "t": 0.0}, "pixels"),
        ({"type": "action"}, "t"),
        ({"type": "reset", "id": [1]}, "id"),
    ],
)
def test_the_schema_names_the_field_it_refuses(message, field):
    with pytest.raises(ProtocolError) as e:
        check_request(message)
    assert e.value.field == field


def test_the_client_needs_no_jax():
    import subprocess
    import sys

    code = (
        "import sys, infuser.client; "
        "bad = [m for m in ('jax', 'equinox', 'diffrax', 'mujoco') "
        "if m in sys.modules]; "
        "assert not bad, bad"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr

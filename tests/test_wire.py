"""Typed tensors and observations on the wire: round trips and every malformed input, named."""

import numpy as np
import pytest

from att_wire.frames import FrameEncoding
from att_wire.observation import (
    ObservationSpec,
    observation_dict_to_proto,
    observation_from_proto,
    observation_to_proto,
)
from att_wire.pb import tensor_pb2
from att_wire.tensors import TensorError, from_proto, to_proto


@pytest.mark.parametrize(
    "dtype", ["uint8", "int8", "int32", "int64", "float16", "float32", "float64", "bool"]
)
def test_tensor_round_trip_keeps_dtype_shape_and_values(dtype):
    rng = np.random.default_rng(0)
    arr = (rng.normal(size=(3, 4, 2)) * 10).astype(dtype)
    back = from_proto(to_proto(arr), "t")
    assert back.dtype == arr.dtype and back.shape == arr.shape
    np.testing.assert_array_equal(back, arr)


def test_big_endian_and_non_contiguous_arrays_travel_as_little_endian_c_order():
    arr = np.arange(12, dtype=">f4").reshape(3, 4).T
    back = from_proto(to_proto(arr), "t")
    np.testing.assert_array_equal(back, arr.astype("<f4"))


def test_byte_count_mismatch_is_named():
    msg = to_proto(np.zeros((2, 3), np.float32))
    msg.data = msg.data[:-1]
    with pytest.raises(TensorError, match=r"^z_vis: shape \[2, 3\] of float32 needs 24 bytes, got 23"):
        from_proto(msg, "z_vis")


def test_dtype_shape_and_finiteness_checks_name_the_field():
    msg = to_proto(np.array([[1.0, np.nan]], np.float32))
    with pytest.raises(TensorError, match="^x: dtype must be uint8"):
        from_proto(msg, "x", dtype="uint8")
    with pytest.raises(TensorError, match=r"^x: expected shape \[\*, 3\]"):
        from_proto(msg, "x", shape=(None, 3))
    with pytest.raises(TensorError, match="^x: expected 3 dimensions"):
        from_proto(msg, "x", ndim=3)
    with pytest.raises(TensorError, match="^x: contains NaN or Inf"):
        from_proto(msg, "x", finite=True)


def test_unspecified_dtype_and_huge_shape_are_refused_before_allocation():
    with pytest.raises(TensorError, match="unsupported dtype DTYPE_UNSPECIFIED"):
        from_proto(tensor_pb2.Tensor(shape=[1]), "t")
    huge = tensor_pb2.Tensor(dtype=tensor_pb2.DTYPE_FLOAT32, shape=[1 << 20, 1 << 20])
    with pytest.raises(TensorError, match="exceeds"):
        from_proto(huge, "t")
    with pytest.raises(TensorError, match="negative dimension"):
        from_proto(tensor_pb2.Tensor(dtype=tensor_pb2.DTYPE_FLOAT32, shape=[-1]), "t")


def test_object_arrays_cannot_be_encoded():
    with pytest.raises(TypeError):
        to_proto(np.array([object()]))


SPEC = ObservationSpec(cameras=("image", "wrist_image"), image_shape=(8, 6), state_dim=8)


def _obs(**over):
    obs = {
        "images": {"image": np.full((8, 6, 3), 7, np.uint8), "wrist_image": np.zeros((8, 6, 3), np.uint8)},
        "state": np.arange(8, dtype=np.float32),
        "instruction": "put the bowl on the plate",
    }
    obs.update(over)
    return obs


def test_observation_round_trip_raw_and_jpeg():
    decoded = observation_from_proto(observation_dict_to_proto(_obs()), SPEC)
    np.testing.assert_array_equal(decoded.images["image"], np.full((8, 6, 3), 7, np.uint8))
    np.testing.assert_array_equal(decoded.state, np.arange(8, dtype=np.float32))
    assert decoded.instruction == "put the bowl on the plate"
    jpeg = observation_from_proto(observation_dict_to_proto(_obs(), encoding=FrameEncoding("jpeg", 95)), SPEC)
    assert jpeg.images["image"].shape == (8, 6, 3)
    assert np.abs(jpeg.images["image"].astype(int) - 7).max() <= 3


@pytest.mark.parametrize(
    ("mutate", "field", "problem"),
    [
        (lambda m: m.images.pop("wrist_image"), r"observation\.images", "missing \\['wrist_image'\\]"),
        (
            lambda m: m.images["extra"].CopyFrom(m.images["image"]),
            r"observation\.images",
            "unexpected \\['extra'\\]",
        ),
        (
            lambda m: to_proto(np.zeros((8, 5, 3), np.uint8), out=m.images["image"].raw),
            r"observation\.images\['image'\]\.raw",
            "expected 8x6, got 8x5",
        ),
        (
            lambda m: to_proto(np.zeros((8, 6, 3), np.float32), out=m.images["image"].raw),
            r"observation\.images\['image'\]\.raw",
            "dtype must be uint8",
        ),
        (
            lambda m: setattr(m.images["image"].raw, "data", b"\x00" * 10),
            r"observation\.images\['image'\]\.raw",
            "has 10 bytes, shape \\[8, 6, 3\\] needs 144",
        ),
        (
            lambda m: setattr(m.images["image"], "jpeg", b"not a jpeg"),
            r"observation\.images\['image'\]\.jpeg",
            "not a JPEG",
        ),
        (
            lambda m: to_proto(np.array([np.nan] * 8, np.float32), out=m.state),
            r"observation\.state",
            "NaN or Inf",
        ),
        (
            lambda m: to_proto(np.zeros(7, np.float32), out=m.state),
            r"observation\.state",
            "expected shape \\[8\\]",
        ),
        (lambda m: setattr(m, "instruction", "   "), r"observation\.instruction", "must not be empty"),
        (lambda m: setattr(m, "instruction", "x" * 5000), r"observation\.instruction", "more than 1024"),
    ],
)
def test_each_malformed_observation_names_its_field(mutate, field, problem):
    msg = observation_dict_to_proto(_obs())
    mutate(msg)
    with pytest.raises(TensorError, match=f"^{field}: .*{problem}"):
        observation_from_proto(msg, SPEC)


def test_encoding_refuses_non_uint8_images():
    with pytest.raises(ValueError, match=r"images\['image'\] must be HxWx3 uint8"):
        observation_to_proto({"image": np.zeros((4, 4), np.uint8)}, None, "x")


def test_spec_validates_itself():
    with pytest.raises(ValueError, match="duplicates"):
        ObservationSpec(cameras=("a", "a"))
    with pytest.raises(ValueError, match="image_shape"):
        ObservationSpec(image_shape=(0, 4))

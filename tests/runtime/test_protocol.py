"""The wire format's structural limits: a hostile frame is refused from its headers, fast and without objects."""

from __future__ import annotations

import time
import tracemalloc

import msgpack
import numpy as np
import pytest
from openpi_client import msgpack_numpy

from dexknot.runtime.protocol import MAX_OBJECTS, ProtocolError, check_structure, unpackb
from tests.deploy.bundle_data import observations

SAMPLES = [None, True, False, 0, 127, 128, -1, -33, 2**40, -(2**40), 1.5, np.float32(2.5).item(), "", "x" * 31,
           "y" * 300, "z" * 70000, b"", b"\0" * 300, b"\1" * 70000, [], [1] * 15, [2] * 16, [3] * 70000, {},
           {"a": 1}, {str(i): i for i in range(20)}, msgpack.ExtType(1, b"abcd"), msgpack.ExtType(2, b"a" * 300),
           [[[[]]]], {"k": [{"x": b"1"}, {"y": [None, 1.0]}]}]


def _count(value) -> int:
    if isinstance(value, list):
        return 1 + sum(_count(v) for v in value)
    if isinstance(value, dict):
        return 1 + sum(_count(k) + _count(v) for k, v in value.items())
    return 1


@pytest.mark.parametrize("value", SAMPLES, ids=range(len(SAMPLES)))
def test_structure_count_matches_msgpack(value) -> None:
    data = msgpack.packb(value, use_bin_type=True)
    assert check_structure(data, max_objects=10**6) == _count(value)
    assert check_structure(msgpack.packb(value, use_bin_type=True, use_single_float=True), 10**6) == _count(value)


def test_an_observation_frame_passes_and_decodes() -> None:
    obs = observations(1)[0]
    frame = msgpack_numpy.packb(obs)
    assert check_structure(frame) < 100
    decoded = unpackb(frame)
    assert np.array_equal(decoded["rgb"], obs["rgb"]) and np.array_equal(decoded["state"], obs["state"])


def test_sixteen_mebibytes_of_empty_maps_are_refused_fast_and_without_memory() -> None:
    # The frame: one array of 16.7 M empty maps (1 byte each), under the 16 MiB byte limit.
    n = 16 * 1024 * 1024 - 8
    frame = b"\xdd" + n.to_bytes(4, "big") + b"\x80" * n
    tracemalloc.start()
    start = time.perf_counter()
    with pytest.raises(ProtocolError, match=f"more than {MAX_OBJECTS} msgpack values"):
        unpackb(frame, 16 * 1024 * 1024)
    seconds = time.perf_counter() - start
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert seconds < 0.5, seconds
    assert peak < 1024 * 1024, peak


def test_deep_nesting_truncation_and_trailing_bytes_are_refused() -> None:
    with pytest.raises(ProtocolError, match="deeper than"):
        unpackb(b"\x91" * 1000 + b"\xc0")
    with pytest.raises(ProtocolError, match="truncated"):
        unpackb(msgpack.packb({"a": b"\0" * 100})[:-10])
    with pytest.raises(ProtocolError, match="truncated"):
        unpackb(b"\xdd\xff\xff\xff\xff")
    with pytest.raises(ProtocolError, match="after the first value"):
        unpackb(msgpack.packb({"a": 1}) + b"\x01")
    with pytest.raises(ProtocolError, match="invalid byte 0xc1"):
        unpackb(b"\xc1")


@pytest.mark.parametrize("shape", [(0, 0, 3), (0, 64, 3), (4, 4, 3)])
def test_an_empty_or_tiny_image_is_refused_by_name(shape) -> None:
    from dexknot.runtime.protocol import parse_observation

    obs = observations(1)[0]
    obs["rgb"] = np.zeros(shape, np.uint8)
    obs["depth"] = np.zeros(shape[:2], np.uint16)
    with pytest.raises(ProtocolError, match=r"observation\['rgb'\]: image of"):
        parse_observation(unpackb(msgpack_numpy.packb(obs)), 26, True)

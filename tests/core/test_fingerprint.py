"""Content fingerprints: equal content gives equal hex, any changed value or array byte another."""

from __future__ import annotations

import numpy as np

from dexknot.core.fingerprint import content_fingerprint


def test_key_order_does_not_matter_and_values_do() -> None:
    a = content_fingerprint({"lr": 3e-4, "epochs": 4, "seed": 0})
    assert a == content_fingerprint({"seed": 0, "epochs": 4, "lr": 3e-4})
    assert a != content_fingerprint({"lr": 3e-4, "epochs": 5, "seed": 0})
    assert len(a) == 64 and int(a, 16) >= 0


def test_arrays_count_byte_for_byte() -> None:
    cloud = np.zeros((4, 3), np.float32)
    base = content_fingerprint({"seed": 0}, [cloud])
    assert base == content_fingerprint({"seed": 0}, [cloud.copy()])
    assert base != content_fingerprint({"seed": 0})
    moved = cloud.copy()
    moved[2, 1] = 1e-6
    assert base != content_fingerprint({"seed": 0}, [moved])
    # A non-contiguous view hashes as its values, not its memory layout.
    transposed = np.arange(6).reshape(2, 3).T
    assert content_fingerprint({}, [transposed]) == content_fingerprint({}, [np.array([[0, 3], [1, 4], [2, 5]])])

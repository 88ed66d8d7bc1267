"""Fingerprints of what a resumable or reusable output was made from (params, seeds, data).

A stage that resumes a run (``train_policy``, ``train_encoder``) or reuses an earlier output
(``dexknot data-scaling``'s expert) stores the fingerprint beside it and goes on only when the
new one matches.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Iterable
from typing import Any

import numpy as np


def content_fingerprint(content: Any, arrays: Iterable[np.ndarray] = ()) -> str:
    """sha256 hex of ``content`` as sorted-key JSON (non-JSON values by ``str``), then of each array's bytes."""
    digest = hashlib.sha256(json.dumps(content, sort_keys=True, default=str).encode())
    for array in arrays:
        digest.update(np.ascontiguousarray(array).tobytes())
    return digest.hexdigest()

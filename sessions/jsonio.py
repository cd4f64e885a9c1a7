"""JSON for messages: strict (no NaN or infinity, which JSON does not have) and compact."""

from __future__ import annotations

import json
import math
from typing import Any


def finite(obj: Any) -> Any:
    """Replace non-finite floats by None, recursively (numpy scalars become floats)."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: finite(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [finite(v) for v in obj]
    if hasattr(obj, "tolist") and not isinstance(obj, str | bytes):  # numpy array or scalar
        return finite(obj.tolist())
    return obj


def dumps(obj: Any) -> bytes:
    return json.dumps(finite(obj), separators=(",", ":"), allow_nan=False).encode()

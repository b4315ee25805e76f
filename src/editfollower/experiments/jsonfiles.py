"""JSON files of the experiments: written strict (NaN and infinities become ``null``, numpy scalars Python
numbers, so that any JSON reader opens them; browsers and ``jq`` refuse Python's ``NaN``), read back with an
error that names the file."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from editfollower.core.errors import DataError
from editfollower.core.files import atomic_write


def clean_json(value: Any) -> Any:
    """``value`` with NaN and infinities as ``None`` and numpy scalars as Python numbers (strict JSON)."""
    if isinstance(value, dict):
        return {str(k): clean_json(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [clean_json(v) for v in value]
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def write_json(path: str | Path, data: dict[str, Any]) -> Path:
    """Write ``data`` as strict JSON (NaN -> null), atomically."""
    text = json.dumps(clean_json(data), indent=2, allow_nan=False) + "\n"
    return atomic_write(path, lambda tmp: tmp.write_text(text), ".json")


def read_json(path: str | Path) -> Any:
    """The JSON value in ``path``.

    Raises:
        DataError: naming the file, when it cannot be read, is not UTF-8 or is not valid JSON.
    """
    path = Path(path)
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as err:
        raise DataError(f"not valid JSON ({err.msg} at line {err.lineno}, column {err.colno})", path) from err
    except UnicodeDecodeError as err:
        raise DataError("not UTF-8 text", path) from err
    except OSError as err:
        raise DataError(f"cannot be read ({err.strerror})", path) from err

"""Read ``traj_data.pkl`` without executing code: a restricted unpickler.

A pickle can call any importable function while loading (``os.system`` through ``__reduce__``), so
GNM trajectory files from the internet must not go through ``pickle.load``. The unpickler here
admits only what a plain dict of numpy arrays needs: numpy's array/dtype/scalar rebuilders (under
both ``numpy.core`` (numpy 1) and ``numpy._core`` (numpy 2) names) and builtin containers.
"""
from __future__ import annotations

import _compat_pickle
import importlib
import io
import pickle
from pathlib import Path
from typing import Any

import numpy as np

from n2n.errors import UserError, listed

# (module, name) pairs a trajectory pickle may reference; both numpy module spellings.
_NUMPY_CORE = ("numpy.core", "numpy._core")
_ALLOWED: frozenset[tuple[str, str]] = frozenset(
    [(f"{core}.multiarray", name) for core in _NUMPY_CORE for name in ("_reconstruct", "scalar")]
    + [(f"{core}.numeric", "_frombuffer") for core in _NUMPY_CORE]  # protocol 5 arrays
    + [("numpy", "ndarray"), ("numpy", "dtype")]
    + [("builtins", n) for n in ("dict", "list", "tuple", "set", "frozenset", "bytearray", "bytes",
                                 "str", "int", "float", "complex", "bool", "slice", "range")]
    + [("collections", "OrderedDict"), ("_codecs", "encode")]  # protocol <= 2 encodes bytes this way
)


class RefusedGlobal(pickle.UnpicklingError):
    def __init__(self, module: str, name: str):
        super().__init__(f"{module}.{name}")
        self.global_name = f"{module}.{name}"


class RestrictedUnpickler(pickle.Unpickler):
    """Unpickler whose ``find_class`` resolves only the allow-listed globals."""

    def find_class(self, module: str, name: str) -> Any:
        # protocol <= 2 pickles spell some globals the Python 2 way: check (and report) the real name
        if (module, name) in _compat_pickle.NAME_MAPPING:
            module, name = _compat_pickle.NAME_MAPPING[(module, name)]
        module = _compat_pickle.IMPORT_MAPPING.get(module, module)
        if (module, name) not in _ALLOWED:
            raise RefusedGlobal(module, name)
        if module.startswith(_NUMPY_CORE):
            # import the spelling this numpy has (numpy 2 warns on numpy.core, numpy 1 lacks _core)
            tail = module.split(".", 2)[2]
            for core in ("numpy._core", "numpy.core"):
                try:
                    return getattr(importlib.import_module(f"{core}.{tail}"), name)
                except (ImportError, AttributeError):
                    continue
        return super().find_class(module, name)


def restricted_load(path: Path | str) -> Any:
    """Unpickle ``path`` with the restricted unpickler; every failure is a one-line UserError."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise UserError(f"{path}: missing (every trajectory needs a traj_data.pkl)") from None
    except OSError as exc:
        raise UserError(f"{path}: cannot read: {exc.strerror or exc}") from None
    try:
        return RestrictedUnpickler(io.BytesIO(data)).load()
    except RefusedGlobal as exc:
        raise UserError(f"{path}: refused pickle global '{exc.global_name}' "
                        f"(traj_data.pkl may hold only numpy arrays and plain containers)") from None
    except (EOFError, pickle.UnpicklingError, ValueError, TypeError, IndexError, KeyError,
            AttributeError, MemoryError, UnicodeDecodeError) as exc:
        what = "truncated" if isinstance(exc, EOFError) or "truncated" in str(exc) else "corrupt"
        detail = f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
        raise UserError(f"{path}: {what} pickle ({detail})") from None


def load_traj_data(path: Path | str) -> dict[str, Any]:
    """Load and check a GNM ``traj_data.pkl``: ``position`` float64 (T, 2), ``yaw`` float64 (T,).

    ``position`` may carry extra columns (z) and ``yaw`` may be (T, 1); both are normalised. Extra
    keys are kept as they are. Raises UserError naming the file for every problem.
    """
    path = Path(path)
    raw = restricted_load(path)
    if not isinstance(raw, dict):
        raise UserError(f"{path}: expected a dict with 'position' and 'yaw', got {type(raw).__name__}")
    missing = [k for k in ("position", "yaw") if k not in raw]
    if missing:
        raise UserError(f"{path}: missing key(s) {', '.join(map(repr, missing))}; "
                        f"found {', '.join(map(repr, sorted(map(str, raw)))) or 'none'}")
    try:
        pos = np.asarray(raw["position"], dtype=np.float64)
        yaw = np.asarray(raw["yaw"], dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise UserError(f"{path}: 'position'/'yaw' are not numeric arrays ({exc})") from None
    if pos.ndim != 2 or pos.shape[1] < 2:
        raise UserError(f"{path}: 'position' must have shape (T, 2), got {pos.shape}")
    if yaw.ndim == 2 and yaw.shape[1] == 1:
        yaw = yaw[:, 0]
    if yaw.ndim != 1:
        raise UserError(f"{path}: 'yaw' must have shape (T,), got {yaw.shape}")
    pos = np.ascontiguousarray(pos[:, :2])
    if len(pos) != len(yaw):
        raise UserError(f"{path}: 'position' has {len(pos)} rows but 'yaw' has {len(yaw)}")
    if len(pos) == 0:
        raise UserError(f"{path}: empty trajectory (0 positions)")
    for key, arr in (("position", pos), ("yaw", yaw)):
        bad_rows = ~np.isfinite(arr).reshape(len(arr), -1).all(axis=1)
        if bad_rows.any():
            kind = "NaN" if np.isnan(arr).any() else "inf"
            raise UserError(f"{path}: '{key}' has {kind} values in {int(bad_rows.sum())} row(s), "
                            f"first at row {int(np.argmax(bad_rows))} (rows {listed(np.flatnonzero(bad_rows))})")
    return {**raw, "position": pos, "yaw": yaw}

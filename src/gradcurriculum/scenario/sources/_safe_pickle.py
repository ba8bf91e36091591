"""A restricted unpickler for ScenarioNet / MetaDrive pickles (untrusted input).

``pickle.load`` runs whatever callable a file names, so a crafted file can execute code.
``SafeUnpickler`` resolves only the globals needed to rebuild numpy arrays and plain
containers and refuses every other one with an error that names the file and the global.
Nothing is imported by name: each allowed global maps to an object resolved here, so a
file cannot make this process import a module.
"""

from __future__ import annotations

import builtins
import pickle
from pathlib import Path

import numpy as np

try:  # numpy >= 2
    from numpy._core import multiarray as _multiarray
    from numpy._core import numeric as _numeric
except ImportError:  # pragma: no cover - numpy 1.x
    from numpy.core import multiarray as _multiarray
    from numpy.core import numeric as _numeric



def _latin1_encode(text: str, encoding: str = "latin1", errors: str = "strict") -> bytes:
    """What protocol <= 2 pickles call (as ``_codecs.encode``) to rebuild ``bytes``; latin-1 only."""
    if encoding not in ("latin1", "latin-1") or not isinstance(text, str):
        raise UnsafePickleError(f"refused _codecs.encode with encoding {encoding!r}")
    return text.encode("latin1", errors)


# (module, name) -> the object it resolves to. numpy 1.x writes ``numpy.core``, numpy 2.x
# ``numpy._core``; both resolve to this numpy's functions.
_ALLOWED: dict[tuple[str, str], object] = {
    **{(m, "_reconstruct"): _multiarray._reconstruct for m in ("numpy.core.multiarray", "numpy._core.multiarray")},
    **{(m, "scalar"): _multiarray.scalar for m in ("numpy.core.multiarray", "numpy._core.multiarray")},
    # protocol 5 (Python 3.14's default) rebuilds arrays from a byte buffer
    **{(m, "_frombuffer"): _numeric._frombuffer for m in ("numpy.core.numeric", "numpy._core.numeric")},
    ("numpy", "ndarray"): np.ndarray,
    ("numpy", "dtype"): np.dtype,
    ("_codecs", "encode"): _latin1_encode,
    # Plain containers as older pickle protocols spell them (protocol >= 4 needs no global).
    **{(m, n): getattr(builtins, n) for m in ("builtins", "__builtin__") for n in ("set", "frozenset", "bytearray")},
}


class UnsafePickleError(pickle.UnpicklingError):
    """A pickle names a global outside the allow-list, or is not a readable pickle."""


class SafeUnpickler(pickle.Unpickler):
    def __init__(self, file, where: str = "pickle"):
        super().__init__(file)
        self.where = where

    def find_class(self, module: str, name: str):
        try:
            return _ALLOWED[(module, name)]
        except KeyError:
            raise UnsafePickleError(
                f"{self.where}: refused global {module}.{name} (only numpy arrays and plain containers are allowed)"
            ) from None

    def persistent_load(self, pid):
        raise UnsafePickleError(f"{self.where}: refused persistent id {pid!r}")


def safe_load(path: str | Path):
    """Load one pickle through ``SafeUnpickler``; errors name the file."""
    path = Path(path)
    try:
        with open(path, "rb") as fh:
            return SafeUnpickler(fh, where=str(path)).load()
    except UnsafePickleError:
        raise
    except (pickle.UnpicklingError, EOFError, ValueError, TypeError, AttributeError, IndexError, KeyError,
            OverflowError, MemoryError) as e:
        raise UnsafePickleError(f"{path}: not a readable pickle ({type(e).__name__}: {e})") from None

"""A restricted unpickler for ScenarioNet / MetaDrive pickles (untrusted input).

``pickle.load`` runs whatever callable a file names, so a crafted file can execute code.
``SafeUnpickler`` resolves only the globals needed to rebuild numpy arrays and plain
containers and refuses every other one with an error that names the file and the global.
Nothing is imported by name: each allowed global maps to an object resolved here, so a
file cannot make this process import a module.

Naming only numpy globals is not enough: ``numpy.dtype`` plus a BUILD state can make a
structured dtype with an object field (and forged flags), and an array of that dtype turns
the file's raw bytes into ``PyObject*`` pointers (memory corruption). So every dtype is
checked when it is made, before any BUILD state is applied to it, and again before it
reaches an array or a scalar:

- allowed: plain bool, integer, float, complex and fixed-width string (``U``, ``S``);
- refused: object, void, structured, subarray, datetime and any dtype with metadata;
- a BUILD state on a dtype must be exactly the state numpy writes for that dtype in some
  byte order (so only the byte order can change, never fields, flags, size or alignment);
- an array's BUILD state must carry raw bytes (a list means an object array).

The unpickler is the pure-Python one (``pickle._Unpickler``) so that BUILD can be checked;
the extension registry opcodes (EXT1/2/4, which can return cached objects without
``find_class``) and persistent ids are refused. After loading, every array and numpy
scalar in the result is checked once more, so no object array is ever returned.

Allowed globals (``_ALLOWED``), each with why it is safe:

- ``numpy.core.multiarray._reconstruct`` / ``numpy._core.multiarray._reconstruct``:
  ``_checked_reconstruct``, which makes an empty plain ``numpy.ndarray`` (subtype must be
  the ``numpy.ndarray`` token below, dtype checked); its content comes only through the
  checked BUILD.
- ``numpy.core.multiarray.scalar`` / ``numpy._core.multiarray.scalar``: ``_checked_scalar``,
  a numpy scalar from a checked dtype and exactly ``itemsize`` raw bytes (numpy copies them
  into a value; no pointer is read).
- ``numpy.core.numeric._frombuffer`` / ``numpy._core.numeric._frombuffer`` (protocol 5):
  ``_checked_frombuffer``, ``np.frombuffer`` over in-band bytes with a checked dtype, then a
  reshape (numpy checks the sizes).
- ``numpy.ndarray``: a token (``_NDARRAY``) that only ``_checked_reconstruct`` accepts; it
  is not callable, so a file cannot call the ``ndarray`` constructor (buffer, offset,
  strides) itself.
- ``numpy.dtype``: ``_checked_dtype``, a *copy* of the dtype (never numpy's shared builtin
  instance, so a BUILD cannot alter float64 for the whole process) from a type string that
  must name an allowed dtype.
- ``_codecs.encode``: ``_latin1_encode``, which protocol <= 2 uses to spell ``bytes``; only
  latin-1 of a ``str``, giving ``bytes``.
- ``builtins.bytes`` / ``__builtin__.bytes``: ``_empty_bytes``, which protocol <= 2 calls
  with no argument for ``b''`` (an empty array's data); any argument is refused.
- ``builtins.set`` / ``frozenset`` / ``bytearray`` (and their ``__builtin__`` spellings of
  protocol <= 2): plain containers of already-unpickled objects (or a byte string); they
  call nothing the file names and accept no BUILD state.
"""

from __future__ import annotations

import builtins
import pickle
from pathlib import Path
from struct import error as struct_error  # what the pure-Python unpickler raises on a truncated field

import numpy as np

try:  # numpy >= 2
    from numpy._core import multiarray as _multiarray
    from numpy._core import numeric as _numeric
except ImportError:  # pragma: no cover - numpy 1.x
    from numpy.core import multiarray as _multiarray
    from numpy.core import numeric as _numeric

_PLAIN_KINDS = "biufcUS"  # bool, int, uint, float, complex, unicode, bytes
MAX_HASHABLE_DEPTH = 100  # tuples / frozensets inside each other (real files: 2)
MAX_HASHABLE_SIZE = 1_000_000  # items of one tuple / frozenset counted through its nested ones


class UnsafePickleError(pickle.UnpicklingError):
    """A pickle names a global outside the allow-list, builds a refused dtype, or is not a readable pickle."""


class _Refused(Exception):
    """Raised by the checked constructors; ``SafeUnpickler`` adds the file name."""


def _check_dtype(dt, what: str = "dtype") -> np.dtype:
    """``dt`` if it is a plain numeric / bool / fixed-width string dtype, equal in every way to numpy's own."""
    if not isinstance(dt, np.dtype):
        raise _Refused(f"refused {what}: a {type(dt).__name__}, expected a numpy dtype")
    if dt.kind not in _PLAIN_KINDS or dt.fields is not None or dt.subdtype is not None or dt.hasobject \
            or dt.metadata is not None:
        raise _Refused(f"refused {what} {str(dt)!r}: only bool, numeric and fixed-width string (U, S) dtypes "
                       "are allowed (no object, void, structured or subarray dtypes)")
    canon = np.dtype(dt.str)
    if (dt.itemsize, dt.alignment, dt.flags, dt.byteorder) != (canon.itemsize, canon.alignment, canon.flags,
                                                               canon.byteorder):
        raise _Refused(f"refused {what} {str(dt)!r}: its size, alignment or flags differ from numpy's {canon!r}")
    return dt


def _checked_dtype(obj, align=False, copy=False) -> np.dtype:
    """``numpy.dtype`` as a pickle calls it: (type string, align, copy); always a fresh copy."""
    if not isinstance(obj, str | bytes) or not isinstance(align, bool) or not isinstance(copy, bool):
        raise _Refused(f"refused numpy.dtype({obj!r}, {align!r}, {copy!r}): expected a type string")
    try:
        dt = np.dtype(obj.decode("latin1") if isinstance(obj, bytes) else obj)
    except (TypeError, ValueError) as e:
        raise _Refused(f"refused numpy.dtype({obj!r}): {e}") from None
    _check_dtype(dt, "numpy.dtype")
    return np.dtype(dt, copy=True)


def _build_dtype(dt: np.dtype, state) -> None:
    """BUILD on a dtype: only the exact state numpy writes for this dtype in one byte order."""
    _check_dtype(dt)
    endian = state[1] if isinstance(state, tuple) and len(state) == 8 else None
    if endian not in ("<", ">", "|", "="):
        raise _Refused(f"refused dtype state {state!r} for {dt!r}: not the state of a plain dtype")
    expected = dt.newbyteorder(endian if endian in "<>" else "=").__reduce__()[2]
    if state != expected:
        raise _Refused(f"refused dtype state {state!r} for {dt!r}: a plain dtype's state is {expected!r} "
                       "(fields, subarrays, flags, sizes are not allowed)")
    dt.__setstate__(state)
    _check_dtype(dt)


def _build_array(a: np.ndarray, state) -> None:
    """BUILD on an array: (version, shape, dtype, fortran, raw bytes) with a plain dtype."""
    if not isinstance(state, tuple) or len(state) not in (4, 5):
        raise _Refused(f"refused array state of type {type(state).__name__}")
    shape, dt, fortran, raw = state[-4:]
    _check_dtype(dt, "array dtype")
    if not isinstance(raw, bytes | bytearray):
        raise _Refused(f"refused array data of type {type(raw).__name__} (only raw bytes; a list is an object array)")
    if not isinstance(shape, tuple) or not all(isinstance(n, int) and n >= 0 for n in shape) \
            or not isinstance(fortran, bool):
        raise _Refused(f"refused array state: shape {shape!r}, fortran {fortran!r}")
    a.__setstate__(state)
    _check_dtype(a.dtype, "array dtype")


class _NdarrayToken:
    """What ``numpy.ndarray`` resolves to: accepted as ``_reconstruct``'s subtype, and nothing else."""

    __slots__ = ()

    def __repr__(self) -> str:
        return "numpy.ndarray (token)"


_NDARRAY = _NdarrayToken()


def _dtype_arg(dtype, what: str) -> np.dtype:
    if isinstance(dtype, np.dtype):
        return _check_dtype(dtype, what)
    return _checked_dtype(dtype)


def _checked_reconstruct(subtype, shape, dtype) -> np.ndarray:
    if subtype is not _NDARRAY:
        raise _Refused(f"refused _reconstruct of {subtype!r} (only numpy.ndarray)")
    if shape != (0,):
        raise _Refused(f"refused _reconstruct shape {shape!r} (numpy writes (0,); the data comes with BUILD)")
    return _multiarray._reconstruct(np.ndarray, shape, _dtype_arg(dtype, "_reconstruct dtype"))


def _checked_scalar(dtype, data=None):
    dt = _check_dtype(dtype, "scalar dtype")
    if not isinstance(data, bytes) or len(data) != dt.itemsize:
        raise _Refused(f"refused scalar of {dt!r} from {type(data).__name__} (expected {dt.itemsize} raw bytes)")
    return _multiarray.scalar(dt, data)


def _checked_frombuffer(buf, dtype, shape, order) -> np.ndarray:
    dt = _check_dtype(dtype, "_frombuffer dtype")
    if not isinstance(buf, bytes | bytearray) or order not in ("C", "F") or not isinstance(shape, tuple):
        raise _Refused(f"refused _frombuffer of {type(buf).__name__}, shape {shape!r}, order {order!r}")
    return _numeric._frombuffer(buf, dt, shape, order)


def _empty_bytes(*args) -> bytes:
    """What protocol <= 2 pickles call (as ``__builtin__.bytes()``) for ``b''``; no arguments allowed."""
    if args:
        raise _Refused(f"refused bytes() with arguments {args!r}")
    return b""


def _latin1_encode(text: str, encoding: str = "latin1", errors: str = "strict") -> bytes:
    """What protocol <= 2 pickles call (as ``_codecs.encode``) to rebuild ``bytes``; latin-1 only."""
    if encoding not in ("latin1", "latin-1") or not isinstance(text, str) or errors != "strict":
        raise _Refused(f"refused _codecs.encode with encoding {encoding!r}")
    return text.encode("latin1")


# (module, name) -> the object it resolves to (why each is safe: the module docstring).
# numpy 1.x writes ``numpy.core``, numpy 2.x ``numpy._core``; both resolve to the checked wrappers.
_ALLOWED: dict[tuple[str, str], object] = {
    **{(m, "_reconstruct"): _checked_reconstruct for m in ("numpy.core.multiarray", "numpy._core.multiarray")},
    **{(m, "scalar"): _checked_scalar for m in ("numpy.core.multiarray", "numpy._core.multiarray")},
    **{(m, "_frombuffer"): _checked_frombuffer for m in ("numpy.core.numeric", "numpy._core.numeric")},
    ("numpy", "ndarray"): _NDARRAY,
    ("numpy", "dtype"): _checked_dtype,
    ("_codecs", "encode"): _latin1_encode,
    **{(m, "bytes"): _empty_bytes for m in ("builtins", "__builtin__")},
    **{(m, n): getattr(builtins, n) for m in ("builtins", "__builtin__") for n in ("set", "frozenset", "bytearray")},
}


class SafeUnpickler(pickle._Unpickler):
    """The pure-Python unpickler with the allow-list, a checked BUILD and no extension registry."""

    dispatch = dict(pickle._Unpickler.dispatch)

    def __init__(self, file, where: str = "pickle"):
        super().__init__(file)
        self.where = where

    def find_class(self, module: str, name: str):
        try:
            return _ALLOWED[(module, name)]
        except (KeyError, TypeError):
            raise UnsafePickleError(
                f"{self.where}: refused global {module}.{name} (only numpy arrays and plain containers are allowed)"
            ) from None

    def persistent_load(self, pid):
        raise UnsafePickleError(f"{self.where}: refused persistent id {pid!r}")

    def _load_build(self) -> None:
        state = self.stack.pop()
        inst = self.stack[-1]
        if isinstance(inst, np.dtype):
            _build_dtype(inst, state)
        elif type(inst) is np.ndarray:
            _build_array(inst, state)
        else:
            raise _Refused(f"refused BUILD state on a {type(inst).__name__}")

    def _refuse_ext(self) -> None:
        raise UnsafePickleError(f"{self.where}: refused extension-registry opcode (EXT1/EXT2/EXT4)")

    def _note_depth(self) -> None:
        """Depth and tree size of a new tuple / frozenset; refused past the limits.

        Hashing a tuple recurses in C without a recursion limit (a dict key nested a million
        deep overflows the C stack: a crash, not a RecursionError), and is not cached, so a
        tuple that holds the one below it twice, 100 times over, takes 2**100 steps to hash.
        """
        o = self.stack[-1]
        if not isinstance(o, tuple | frozenset):
            return
        depth, size = 1, 1
        for e in o:
            hit = self._depths.get(id(e)) if isinstance(e, tuple | frozenset) else None
            if hit is not None and hit[0] is e:
                depth, size = max(depth, hit[1] + 1), size + hit[2]
            else:
                size += 1
        if depth > MAX_HASHABLE_DEPTH or size > MAX_HASHABLE_SIZE:
            raise UnsafePickleError(f"{self.where}: not a readable pickle (tuples nested {depth} deep / "
                                    f"{size} items; at most {MAX_HASHABLE_DEPTH} / {MAX_HASHABLE_SIZE})")
        self._depths[id(o)] = (o, depth, size)  # the object is kept so that its id is not reused while loading

    def load(self):
        self._depths: dict[int, tuple[object, int, int]] = {}
        try:
            return super().load()
        finally:
            self._depths = {}

    dispatch[pickle.BUILD[0]] = _load_build
    for _op in (pickle.EXT1, pickle.EXT2, pickle.EXT4):
        dispatch[_op[0]] = _refuse_ext
    for _op in (pickle.TUPLE, pickle.TUPLE1, pickle.TUPLE2, pickle.TUPLE3, pickle.FROZENSET, pickle.REDUCE,
                pickle.NEWOBJ, pickle.NEWOBJ_EX, pickle.INST, pickle.OBJ):
        dispatch[_op[0]] = (lambda f: lambda self: (f(self), self._note_depth()))(dispatch[_op[0]])
    del _op


def check_loaded(obj, where: str) -> None:
    """Every array and numpy scalar reachable through containers has a plain dtype (iterative: no recursion)."""
    stack, seen = [obj], set()
    while stack:
        o = stack.pop()
        if id(o) in seen:
            continue
        seen.add(id(o))
        if isinstance(o, dict):
            stack.extend(o.keys())
            stack.extend(o.values())
        elif isinstance(o, list | tuple | set | frozenset):
            stack.extend(o)
        elif isinstance(o, np.ndarray | np.generic):
            if type(o) is not np.ndarray and not isinstance(o, np.generic):
                raise UnsafePickleError(f"{where}: refused array subclass {type(o).__name__}")
            try:
                _check_dtype(o.dtype)
            except _Refused as e:
                raise UnsafePickleError(f"{where}: {e}") from None
        elif isinstance(o, np.dtype | _NdarrayToken):
            raise UnsafePickleError(f"{where}: refused a bare {type(o).__name__} in the data")


def safe_load(path: str | Path):
    """Load one pickle through ``SafeUnpickler``; every error is an ``UnsafePickleError`` naming the file."""
    path = Path(path)
    try:
        with open(path, "rb") as fh:
            obj = SafeUnpickler(fh, where=str(path)).load()
    except UnsafePickleError:
        raise
    except _Refused as e:
        raise UnsafePickleError(f"{path}: {e}") from None
    except RecursionError:
        raise UnsafePickleError(f"{path}: not a readable pickle (nested too deeply)") from None
    except (pickle.UnpicklingError, EOFError, ValueError, TypeError, AttributeError, IndexError, KeyError,
            OverflowError, MemoryError, struct_error) as e:
        raise UnsafePickleError(f"{path}: not a readable pickle ({type(e).__name__}: {e})") from None
    try:
        check_loaded(obj, str(path))
    except RecursionError:  # pragma: no cover - check_loaded is iterative
        raise UnsafePickleError(f"{path}: not a readable pickle (nested too deeply)") from None
    return obj


"""The restricted unpickler: refuses every global outside numpy arrays and plain containers."""

import os
import pickle

import numpy as np
import pytest
from sourcedata import SN_DIR, write_pickle

from gradcurriculum.scenario.sources._safe_pickle import UnsafePickleError, safe_load
from gradcurriculum.scenario.sources.scenarionet import ScenarioNetError, load_scenario


class _Exploit:
    def __init__(self, cmd):
        self.cmd = cmd

    def __reduce__(self):
        return (os.system, (self.cmd,))


def test_refuses_os_system_and_names_file_and_global(tmp_path):
    marker = tmp_path / "pwned"
    path = write_pickle(tmp_path / "evil.pkl", {"tracks": _Exploit(f"touch {marker}")})
    with pytest.raises(UnsafePickleError) as e:
        safe_load(path)
    assert str(path) in str(e.value)
    assert f"{os.system.__module__}.system" in str(e.value)  # posix.system on Linux
    assert not marker.exists()
    with pytest.raises(ScenarioNetError, match="refused global .*system"):
        load_scenario(path)


@pytest.mark.parametrize("obj", [eval, pickle.loads, np.load, np.lib.format.read_array])
def test_refuses_other_callables(tmp_path, obj):
    path = write_pickle(tmp_path / "x.pkl", {"a": obj})
    with pytest.raises(UnsafePickleError, match="refused global"):
        safe_load(path)


@pytest.mark.parametrize("protocol", [2, 4, 5])
def test_loads_arrays_scalars_and_containers(tmp_path, protocol):
    obj = {"a": np.arange(6.0).reshape(2, 3), "b": np.float32(1.5), "c": {1, 2}, "d": frozenset("x"),
           "e": [("s", None, True)], "f": np.array(["LANE_STATE_GO"]), "g": bytearray(b"ab")}
    got = safe_load(write_pickle(tmp_path / "ok.pkl", obj, protocol))
    assert np.array_equal(got["a"], obj["a"]) and got["a"].dtype == np.float64
    assert got["b"] == np.float32(1.5) and got["c"] == {1, 2} and got["d"] == frozenset("x")
    assert got["e"] == obj["e"] and got["f"][0] == "LANE_STATE_GO" and got["g"] == obj["g"]


def test_truncated_pickle_is_an_error_naming_the_file(tmp_path):
    path = tmp_path / "cut.pkl"
    path.write_bytes(pickle.dumps({"a": np.zeros(100)})[:50])
    with pytest.raises(UnsafePickleError, match="cut.pkl: not a readable pickle"):
        safe_load(path)


def test_loads_the_real_scenarionet_files():
    if not SN_DIR.is_dir():
        pytest.skip(f"real data not available: {SN_DIR} is absent")
    for name in ("scene-0757.pkl", "scene-0796.pkl"):
        sc = safe_load(SN_DIR / name)
        assert set(sc) >= {"id", "metadata", "tracks", "map_features", "dynamic_map_states"}
        assert isinstance(sc["tracks"]["ego"]["state"]["position"], np.ndarray)


# --- dtype attacks (issue 17): a structured dtype with an object field, forged flags ------------------------
# The pickles are assembled from opcodes and from objects whose __reduce__ names numpy's callables; pickling
# them runs nothing, and the tests never index a loaded array.

try:
    from numpy._core.multiarray import _reconstruct
except ImportError:  # pragma: no cover - numpy 1.x
    from numpy.core.multiarray import _reconstruct

OBJECT_FIELD_STATE = (3, "|", None, ("a",), {"a": (np.dtype("O"), 0)}, 8, 1, 0)  # flags 0: "no objects" (forged)


class _FakeDtype:
    """Pickles as numpy.dtype(kind) + BUILD(state)."""

    def __init__(self, kind, state):
        self.kind, self.state = kind, state

    def __reduce__(self):
        return (np.dtype, (self.kind, False, True), self.state)


class _FakeArray:
    """Pickles as _reconstruct(ndarray, (0,), b'b') + BUILD((1, shape, dtype, False, raw))."""

    def __init__(self, dtype, raw=b"A" * 8, shape=(1,)):
        self.dtype, self.raw, self.shape = dtype, raw, shape

    def __reduce__(self):
        return (_reconstruct, (np.ndarray, (0,), b"b"), (1, self.shape, self.dtype, False, self.raw))


def _frag(obj) -> bytes:
    """The opcodes that push ``obj`` (protocol 2, without PROTO and STOP)."""
    return pickle.dumps(obj, protocol=2)[2:-1]


def _asm(*parts: bytes) -> bytes:
    return pickle.PROTO + b"\x02" + b"".join(parts) + pickle.STOP


def _load_checked(path) -> None:
    """safe_load, then walk the result: no array or scalar may hold objects. Takes only the path, so that a
    failing test's traceback never shows (reprs, i.e. indexes) a loaded array."""
    stack = [safe_load(path)]
    while stack:
        o = stack.pop()
        if isinstance(o, dict):
            stack.extend(o.values())
        elif isinstance(o, list | tuple):
            stack.extend(o)
        elif isinstance(o, np.ndarray | np.generic) and (o.dtype.fields is not None or o.dtype.kind in "OV"):
            raise AssertionError(f"an array of dtype {o.dtype.descr} was returned")


@pytest.mark.parametrize("protocol", [2, 4, 5])
def test_attack_structured_object_dtype_array_is_refused(tmp_path, protocol):
    """The issue's attack: a V8 dtype rebuilt by BUILD into {'a': object} with forged flags 0, then an array whose
    8 raw bytes would be read as a PyObject* at 0x4141414141414141."""
    path = write_pickle(tmp_path / "attack.pkl", {"tracks": _FakeArray(_FakeDtype("V8", OBJECT_FIELD_STATE))},
                        protocol)
    with pytest.raises(UnsafePickleError) as e:
        _load_checked(path)
    assert str(path) in str(e.value) and "refused numpy.dtype '|V8'" in str(e.value)
    with pytest.raises(ScenarioNetError, match="attack.pkl: refused numpy.dtype"):
        load_scenario(path)


@pytest.mark.parametrize("kind, state, match", [
    ("f8", (3, "|", None, ("a",), {"a": (np.dtype("f8"), 0)}, 8, 1, 0), "refused dtype state"),  # made structured
    ("f8", (3, "<", None, None, None, -1, -1, 63), "refused dtype state"),  # flags of an object dtype
    ("S3", (3, "|", None, None, None, 300, 1, 0), "refused dtype state"),  # itemsize larger than the type
    ("O8", (3, "|", None, None, None, -1, -1, 63), "refused numpy.dtype 'object'"),
    ("V8", (3, "|", None, None, None, 8, 1, 0), "refused numpy.dtype '|V8'"),
    ("M8", (4, "<", None, None, None, -1, -1, 0, (None, (b"s", 1, 1, 1))), "refused numpy.dtype 'datetime64'"),
])
def test_refuses_dtypes_that_are_not_plain(tmp_path, kind, state, match):
    path = write_pickle(tmp_path / "d.pkl", {"a": _FakeArray(_FakeDtype(kind, state), raw=b"\0" * 8)})
    with pytest.raises(UnsafePickleError, match=match):
        _load_checked(path)


def test_refuses_a_dtype_rebuilt_after_an_array_uses_it(tmp_path):
    """BUILD on a dtype already inside an array: refused before numpy applies the state (else the array would
    turn into one of objects)."""
    d = pickle.LONG_BINPUT + (200).to_bytes(4, "little")
    get_d = pickle.LONG_BINGET + (200).to_bytes(4, "little")
    data = _asm(
        pickle.MARK,
        pickle.GLOBAL + b"numpy\ndtype\n", _frag(("f8", False, True)), pickle.REDUCE, d,
        _frag((3, "<", None, None, None, -1, -1, 0)), pickle.BUILD,
        pickle.GLOBAL + b"numpy._core.multiarray\n_reconstruct\n", _frag((np.ndarray, (0,), b"b")), pickle.REDUCE,
        pickle.MARK, _frag(1), _frag((1,)), get_d, pickle.NEWFALSE, _frag(b"\0" * 8), pickle.TUPLE, pickle.BUILD,
        get_d, _frag((3, "<", None, None, None, -1, -1, 63)), pickle.BUILD,  # the flags of an object dtype
        pickle.LIST,
    )
    (tmp_path / "late.pkl").write_bytes(data)
    with pytest.raises(UnsafePickleError, match="late.pkl: refused dtype state"):
        _load_checked(tmp_path / "late.pkl")


def test_refuses_object_array_data_scalars_and_the_ndarray_constructor(tmp_path):
    # an array state whose data is a list: numpy's object-array pickle
    path = write_pickle(tmp_path / "list.pkl", _FakeArray(np.dtype("f8"), raw=[1, 2]))
    with pytest.raises(UnsafePickleError, match="list.pkl: refused array data of type list"):
        safe_load(path)
    # a scalar of a void dtype from raw bytes
    (tmp_path / "scalar.pkl").write_bytes(_asm(
        pickle.GLOBAL + b"numpy._core.multiarray\nscalar\n",
        pickle.GLOBAL + b"numpy\ndtype\n", _frag(("V8", False, True)), pickle.REDUCE,
        _frag(b"A" * 8), pickle.TUPLE2, pickle.REDUCE))
    with pytest.raises(UnsafePickleError, match="scalar.pkl: refused numpy.dtype '|V8'"):
        safe_load(tmp_path / "scalar.pkl")
    # numpy.ndarray(shape, dtype, buffer, offset, strides) called directly
    (tmp_path / "ctor.pkl").write_bytes(_asm(
        pickle.GLOBAL + b"numpy\nndarray\n", _frag(((4,), "f8", b"\0" * 8, 0, (8,))), pickle.REDUCE))
    with pytest.raises(UnsafePickleError, match="ctor.pkl: not a readable pickle"):
        safe_load(tmp_path / "ctor.pkl")
    # a BUILD state on a set, and an extension-registry reference
    (tmp_path / "build.pkl").write_bytes(_asm(pickle.EMPTY_SET, _frag({"x": 1}), pickle.BUILD))
    with pytest.raises(UnsafePickleError, match="build.pkl: refused BUILD state on a set"):
        safe_load(tmp_path / "build.pkl")
    (tmp_path / "ext.pkl").write_bytes(_asm(pickle.EXT1 + b"\x01"))
    with pytest.raises(UnsafePickleError, match="ext.pkl: refused extension-registry opcode"):
        safe_load(tmp_path / "ext.pkl")


def test_deeply_nested_and_exponential_tuples_are_errors_naming_the_file(tmp_path):
    # a dict key nested 200000 deep: hashing it recurses in C (a million deep crashes the process)
    (tmp_path / "deep.pkl").write_bytes(_asm(pickle.EMPTY_DICT, pickle.EMPTY_TUPLE, pickle.TUPLE1 * 200_000,
                                             _frag(1), pickle.SETITEM))
    with pytest.raises(UnsafePickleError, match="deep.pkl: not a readable pickle .*nested 101 deep"):
        safe_load(tmp_path / "deep.pkl")
    # t_k+1 = (t_k, t_k), 40 times: 2**40 items to hash
    step = pickle.BINGET + b"\x00" + pickle.BINGET + b"\x00" + pickle.TUPLE2 + pickle.BINPUT + b"\x00"
    (tmp_path / "wide.pkl").write_bytes(_asm(pickle.EMPTY_TUPLE, pickle.BINPUT + b"\x00", step * 40))
    with pytest.raises(UnsafePickleError, match="wide.pkl: not a readable pickle .*items"):
        safe_load(tmp_path / "wide.pkl")


def test_recursion_error_is_the_module_error_naming_the_file(tmp_path, monkeypatch):
    from gradcurriculum.scenario.sources import _safe_pickle

    def boom(self):
        raise RecursionError("maximum recursion depth exceeded")

    path = write_pickle(tmp_path / "r.pkl", [[1]])
    monkeypatch.setitem(_safe_pickle.SafeUnpickler.dispatch, pickle.EMPTY_LIST[0], boom)
    with pytest.raises(UnsafePickleError, match="r.pkl: not a readable pickle .nested too deeply"):
        safe_load(path)


def test_big_endian_and_string_arrays_still_load(tmp_path):
    obj = {"be": np.arange(4, dtype=">f8"), "u": np.array(["ab", "c"]), "s": np.array([b"xy"]),
           "b": np.array([True, False]), "c": np.array([1 + 2j]), "i": np.int16(-3), "z": np.zeros((0, 3))}
    for protocol in (2, 5):
        path = write_pickle(tmp_path / f"ok{protocol}.pkl", obj, protocol)
        got, plain = safe_load(path), pickle.loads(path.read_bytes())  # the same as the unrestricted loader
        for k, v in obj.items():
            assert np.array_equal(got[k], v) and got[k].dtype == plain[k].dtype and got[k].shape == v.shape, k

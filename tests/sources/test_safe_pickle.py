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

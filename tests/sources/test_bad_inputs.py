"""Malformed-input corpus for the source readers, run through the CLI (issue 17).

Each case is one good input plus one broken one. Without --skip-invalid the import must end
in exit code 2 with ONE ``error:`` line naming the file and the field, no traceback, and no
output left behind; with --skip-invalid the bad input is reported as skipped and the good
one imported. ``BAD_CASES`` prints every case's message (``python tests/sources/test_bad_inputs.py``).
"""

from __future__ import annotations

import json
import os
import pickle

import numpy as np
import pytest
from sourcedata import av2_frames, av2_map, sn_scenario, write_av2_dir, write_pickle
from test_safe_pickle import OBJECT_FIELD_STATE, _FakeArray, _FakeDtype
from typer.testing import CliRunner

from gradcurriculum.cli import app
from gradcurriculum.scenario.sources.gameformer_npz import sample_to_npz_arrays
from gradcurriculum.scenario.store import ScenarioStore
from scenes import make_items

runner = CliRunner()


def cli(verb: str, src, out, *extra: str):
    return runner.invoke(app, ["data", verb, str(src), "--out", str(out), "--workers", "1", "--no-progress", *extra])


def assert_one_line_error(r, out, *needles: str) -> str:
    """Exit 2, one ``error:`` line holding every needle, no traceback, nothing left where the store would go."""
    assert r.exit_code == 2, r.output
    assert isinstance(r.exception, SystemExit), r.exception
    errors = [line for line in r.output.splitlines() if line.startswith("error:")]
    assert len(errors) == 1, r.output
    assert "Traceback" not in r.output
    for needle in needles:
        assert needle in errors[0], (needle, errors[0])
    assert not out.exists() and not list(out.parent.glob(f".{out.name}*")), list(out.parent.iterdir())
    return errors[0]


def assert_skipped(r, out, bad_name: str, written: int) -> None:
    assert r.exit_code == 0, r.output
    skipped = [line for line in r.output.splitlines() if line.startswith("skipped:")]
    assert len(skipped) == 1 and bad_name in skipped[0], r.output
    assert len(ScenarioStore(out)) == written


# --- ScenarioNet ---------------------------------------------------------------------------------------------

class _System:
    def __reduce__(self):
        return (os.system, ("true",))


def _sn(**changes):
    """A good scenario with nested changes: key path 'a.b' -> value (None deletes)."""
    sc = sn_scenario(sid="bad")
    for path, value in changes.items():
        *parents, last = path.split(".")
        d = sc
        for p in parents:
            d = d[p]
        if value is None:
            del d[last]
        else:
            d[last] = value
    return sc


def _deep_tuple(n: int):
    t = ()
    for _ in range(n):
        t = (t,)
    return t


SN_CASES = {
    "truncated": (lambda p: p.write_bytes(pickle.dumps(sn_scenario(sid="bad"))[:300]), "not a readable pickle"),
    "attack object dtype": (lambda p: write_pickle(p, {"id": "x", "a": _FakeArray(_FakeDtype("V8",
                                                                                            OBJECT_FIELD_STATE))}),
                            "refused numpy.dtype '|V8'"),
    "os.system": (lambda p: write_pickle(p, {"id": _System()}), "refused global"),
    "not a dict": (lambda p: write_pickle(p, [1, 2]), "not a scenario description"),
    "missing key": (lambda p: write_pickle(p, _sn(tracks=None)), "missing field 'tracks'"),
    "ts wrong type": (lambda p: write_pickle(p, _sn(**{"metadata.ts": ["a", "b"]})), "field 'metadata.ts'"),
    "ts NaN": (lambda p: write_pickle(p, _sn(**{"metadata.ts": np.full(121, np.nan)})), "field 'metadata.ts'"),
    "sample_rate text": (lambda p: write_pickle(p, _sn(**{"metadata.ts": None, "metadata.sample_rate": "fast"})),
                         "field 'metadata.sample_rate'"),
    "length text": (lambda p: write_pickle(p, _sn(**{"metadata.ts": None, "length": "long"})), "field 'length'"),
    "rear axle NaN": (lambda p: write_pickle(p, _sn(**{"metadata.ego_vehicle_parameters":
                                                       {"rear_axle_to_center": float("nan")}})),
                      "field 'metadata.ego_vehicle_parameters.rear_axle_to_center'"),
    "sdc_id a list": (lambda p: write_pickle(p, _sn(**{"metadata.sdc_id": ["ego"]})), "field 'metadata.sdc_id'"),
    "position text": (lambda p: write_pickle(p, _sn(**{"tracks.ego.state.position": [["a", "b"]] * 121})),
                      "field \"tracks['ego'].state.position\""),
    "polyline wrong shape": (lambda p: write_pickle(p, _sn(**{"map_features.ego_lane.polyline": np.zeros(5)})),
                             "field \"map_features['ego_lane'].polyline\""),
    "light states not a list": (lambda p: write_pickle(p, _sn(**{"dynamic_map_states.tl0.state.object_state": 3})),
                                "field \"dynamic_map_states['tl0'].state.object_state\""),
    "deeply nested": (lambda p: write_pickle(p, {"id": {_deep_tuple(150): 1}}), "nested"),
    "duplicate scenario": (lambda p: write_pickle(p, sn_scenario(sid="good")), "field 'scenario_id'"),
}


@pytest.mark.parametrize("case", list(SN_CASES))
def test_scenarionet_bad_input(tmp_path, case):
    make, needle = SN_CASES[case]
    src = tmp_path / "sn"
    write_pickle(src / "a_good.pkl", sn_scenario(sid="good"))
    make(src / "b_bad.pkl")
    out = tmp_path / "store"
    assert_one_line_error(cli("import-scenarionet", src, out), out, "b_bad.pkl", needle)
    assert_skipped(cli("import-scenarionet", src, out, "--skip-invalid"), out, "b_bad.pkl", 1)


# --- Argoverse 2 ---------------------------------------------------------------------------------------------

def _av2_df(**changes):
    df = av2_frames("bad")
    for col, fn in changes.items():
        df[col] = fn(df[col])
    return df


def _av2_map(fn):
    m = av2_map()
    fn(m)
    return m


AV2_CASES = {
    "truncated parquet": ("parquet", lambda d: _truncate(next(d.glob("*.parquet"))), "not a readable parquet"),
    "position text": ("parquet", lambda d: _parquet(d, _av2_df(position_x=lambda c: c.astype(str))),
                      "column 'position_x'"),
    "missing column": ("parquet", lambda d: _parquet(d, av2_frames("bad").drop(columns=["heading"])), "heading"),
    "NaN position": ("parquet", lambda d: _parquet(d, _av2_df(position_y=lambda c: c.where(c.index != 5))),
                     "column 'position_y'"),
    "NaN timestep": ("parquet", lambda d: _parquet(d, _av2_df(timestep=lambda c: c.astype(float).where(c.index != 7))),
                     "column 'timestep'"),
    "truncated map": ("json", lambda d: _truncate(next(d.glob("*.json"))), "not a readable JSON map"),
    "map missing key": ("json", lambda d: _json(d, _av2_map(lambda m: m.pop("lane_segments"))),
                        "field 'lane_segments'"),
    "lane id text": ("json", lambda d: _json(d, _av2_map(lambda m: m["lane_segments"]["2"].update(id="two"))),
                     "field \"lane_segments['2'].id\""),
    "successors not a list": ("json", lambda d: _json(d, _av2_map(lambda m: m["lane_segments"]["1"]
                                                                  .update(successors=2))),
                              "field \"lane_segments['1'].successors\""),
    "neighbour a dict": ("json", lambda d: _json(d, _av2_map(lambda m: m["lane_segments"]["1"]
                                                             .update(left_neighbor_id={"id": 4}))),
                         "field \"lane_segments['1'].left_neighbor_id\""),
    "lane_type a list": ("json", lambda d: _json(d, _av2_map(lambda m: m["lane_segments"]["3"]
                                                             .update(lane_type=["VEHICLE"]))),
                         "field \"lane_segments['3'].lane_type\""),
    "centerline point without y": ("json", lambda d: _json(d, _av2_map(lambda m: m["lane_segments"]["1"]
                                                                       ["centerline"][0].pop("y"))),
                                   "field \"lane_segments['1'].centerline\""),
    "crossing edge NaN": ("json", lambda d: _json(d, _av2_map(lambda m: m["pedestrian_crossings"]["77"]["edge1"][0]
                                                              .update(x=float("nan")))),
                          "field \"pedestrian_crossings['77'].edge1\""),
}


def _truncate(path):
    path.write_bytes(path.read_bytes()[: len(path.read_bytes()) // 2])


def _parquet(d, df):
    df.to_parquet(next(d.glob("*.parquet")), index=False)


def _json(d, m):
    next(d.glob("*.json")).write_text(json.dumps(m))


@pytest.mark.parametrize("case", list(AV2_CASES))
def test_av2_bad_input(tmp_path, case):
    which, spoil, needle = AV2_CASES[case]
    root = tmp_path / "av2"
    write_av2_dir(root, sid="good")
    bad = write_av2_dir(root, sid="bad")
    spoil(bad)
    name = "scenario_bad.parquet" if which == "parquet" else "log_map_archive_bad.json"
    out = tmp_path / "store"
    assert_one_line_error(cli("import-av2", root, out), out, name, needle)
    assert_skipped(cli("import-av2", root, out, "--skip-invalid"), out, name, 1)


# --- GameFormer .npz -----------------------------------------------------------------------------------------

def _good_arrays():
    sample, meta = make_items(1, seed=3)[0]
    return sample_to_npz_arrays(sample, meta["map_name"], meta["token"])


def _npz(path, **changes):
    arrays = _good_arrays()
    for k, v in changes.items():
        if v is None:
            del arrays[k]
        else:
            arrays[k] = v(arrays[k]) if callable(v) else v
    np.savez(path, **arrays)


NPZ_CASES = {
    "truncated": (lambda p: (_npz(p), _truncate(p)), "not a readable .npz file"),
    "not a zip": (lambda p: p.write_bytes(b"PK\x03\x04 garbage"), "not a readable .npz file"),
    "missing key": (lambda p: _npz(p, ego_agent_past=None), "missing key 'ego_agent_past'"),
    "wrong dtype": (lambda p: _npz(p, ego_agent_past=lambda a: a.astype(np.float64)), "key 'ego_agent_past'"),
    "wrong shape": (lambda p: _npz(p, lanes=lambda a: a[:3]), "key 'lanes'"),
    "NaN": (lambda p: _npz(p, ego_agent_past=lambda a: np.where(a == a.flat[0], np.nan, a).astype(a.dtype)),
            "key 'ego_agent_past' contains NaN"),
    "object array": (lambda p: _npz(p, token=np.array([{"x": 1}], dtype=object)), "key 'token' is an object array"),
    "map_name a number": (lambda p: _npz(p, map_name=np.array(3.0)), "key 'map_name'"),
}


@pytest.mark.parametrize("case", list(NPZ_CASES))
def test_npz_bad_input(tmp_path, case):
    make, needle = NPZ_CASES[case]
    src = tmp_path / "npz"
    src.mkdir()
    _npz(src / "a_good.npz")
    make(src / "b_bad.npz")
    out = tmp_path / "store"
    assert_one_line_error(cli("import-npz", src, out), out, "b_bad.npz", needle)
    assert_skipped(cli("import-npz", src, out, "--skip-invalid"), out, "b_bad.npz", 1)


def test_a_field_the_reader_does_not_name_still_gives_the_file(tmp_path, monkeypatch):
    """The converters' last resort: an unexpected error in a reader is one line with the file, and honours
    --skip-invalid (it used to escape as a bare exception with a traceback)."""
    from gradcurriculum.scenario.sources import scenarionet

    def broken(scene, *a, **k):
        raise TypeError("unsupported operand")

    monkeypatch.setattr(scenarionet, "extract_features", broken)
    src = tmp_path / "sn"
    write_pickle(src / "a.pkl", sn_scenario(sid="a"))
    out = tmp_path / "store"
    assert_one_line_error(cli("import-scenarionet", src, out), out, "a.pkl: cannot be converted (TypeError")


def test_real_scenarionet_file_next_to_a_bad_one(tmp_path):
    from sourcedata import SN_DIR

    if not SN_DIR.is_dir():
        pytest.skip(f"real data not available: {SN_DIR} is absent")
    src = tmp_path / "sn"
    src.mkdir()
    (src / "scene-0757.pkl").write_bytes((SN_DIR / "scene-0757.pkl").read_bytes())
    write_pickle(src / "zz_attack.pkl", {"a": _FakeArray(_FakeDtype("V8", OBJECT_FIELD_STATE))})
    out = tmp_path / "store"
    assert_one_line_error(cli("import-scenarionet", src, out), out, "zz_attack.pkl", "refused numpy.dtype")
    r = cli("import-scenarionet", src, out, "--skip-invalid")
    assert_skipped(r, out, "zz_attack.pkl", 1)
    assert ScenarioStore(out).manifest["group"].tolist() == ["scene-0757"]


def test_a_bad_split_is_an_error_of_the_import(tmp_path):
    """--val-fraction on one group cannot split: one line, no store (SplitError becomes the source's error)."""
    src = tmp_path / "sn"
    write_pickle(src / "a.pkl", sn_scenario(sid="a"))
    out = tmp_path / "store"
    r = cli("import-scenarionet", src, out, "--val-fraction", "0.5")
    assert_one_line_error(r, out, "group")


if __name__ == "__main__":  # print "case -> message" for the closing note
    import tempfile
    from pathlib import Path

    for reader, cases, verb in [("scenarionet", SN_CASES, "import-scenarionet"), ("av2", AV2_CASES, "import-av2"),
                                ("npz", NPZ_CASES, "import-npz")]:
        for case, spec in cases.items():
            with tempfile.TemporaryDirectory() as d:
                d = Path(d)
                if reader == "scenarionet":
                    write_pickle(d / "sn" / "a_good.pkl", sn_scenario(sid="good"))
                    spec[0](d / "sn" / "b_bad.pkl")
                    src = d / "sn"
                elif reader == "av2":
                    write_av2_dir(d / "av2", sid="good")
                    spec[1](write_av2_dir(d / "av2", sid="bad"))
                    src = d / "av2"
                else:
                    (d / "npz").mkdir()
                    _npz(d / "npz" / "a_good.npz")
                    spec[0](d / "npz" / "b_bad.npz")
                    src = d / "npz"
                r = cli(verb, src, d / "store")
                line = [x for x in r.output.splitlines() if x.startswith("error:")]
                print(f"{reader} / {case} -> {line[0].replace(str(d), '<tmp>') if line else r.output}")

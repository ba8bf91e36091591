"""GameFormer-Planner ``.npz`` caches: import into the store and export back, losslessly.

One file per scenario, ``{map_name}_{token}.npz``, keys as in ``reference/gameformer.md``.
The format has no validity masks; on import they are read off the zeros the release
writes for padding, once, here (never at training time):

- a neighbour slot is valid where any of its past values is non-zero; its past frames
  are all marked observed (the release fills frames before the first observation, so
  per-frame history validity is not recoverable);
- a neighbour future step is valid where any of its (x, y, heading) is non-zero;
- a map element (lane, crosswalk, route lane) is valid where any of its values is
  non-zero, and then all its points are (elements are resampled to a fixed count).

Files are opened with ``allow_pickle=False``: an object array inside an ``.npz`` is
rejected, never unpickled.
"""

from __future__ import annotations

import shutil
import zipfile
from collections.abc import Iterator
from pathlib import Path

import numpy as np
from tqdm import tqdm

from gradcurriculum.io import publish_dir, temp_dir_beside
from gradcurriculum.scenario.contract import FIELD_BY_NAME, FIELDS, NPZ_KEYS, validate_sample
from gradcurriculum.scenario.sources._import import (
    CONVERSION_ERRORS,
    SourceImportReport,
    conversion_error,
    run_import,
)
from gradcurriculum.scenario.splits import SplitSpec
from gradcurriculum.scenario.store import ScenarioStore

SOURCE = "gameformer_npz"
_STRING_KEYS = ("map_name", "token")


class NpzError(ValueError):
    """A GameFormer .npz file that does not meet the format."""


def read_npz(path: str | Path, split: str = "train") -> tuple[dict[str, np.ndarray], dict[str, str]]:
    """One ``.npz`` -> (contract sample, manifest row). Raises NpzError naming file and field."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as npz:
            raw = {}
            for key in (*_STRING_KEYS, *NPZ_KEYS):
                if key not in npz.files:
                    raise NpzError(f"{path}: missing key {key!r} (has {sorted(npz.files)})")
                try:
                    raw[key] = npz[key]
                except ValueError as e:
                    what = ("is an object array (a pickle); refused" if "allow_pickle" in str(e)
                            else "cannot be read")
                    raise NpzError(f"{path}: key {key!r} {what} ({e})") from None
    except NpzError:
        raise
    except (zipfile.BadZipFile, OSError, EOFError, ValueError) as e:
        raise NpzError(f"{path}: not a readable .npz file ({type(e).__name__}: {e})") from None

    meta_values = {}
    for key in _STRING_KEYS:
        v = raw[key]
        if v.dtype.kind != "U" or v.ndim != 0:
            raise NpzError(f"{path}: key {key!r} is {v.dtype} {v.shape}, expected a 0-d unicode string")
        meta_values[key] = str(v)

    sample: dict[str, np.ndarray] = {}
    for key, name in NPZ_KEYS.items():
        spec, a = FIELD_BY_NAME[name], raw[key]
        if a.dtype != spec.dtype or a.shape != spec.shape:
            raise NpzError(f"{path}: key {key!r} is {a.dtype} {a.shape}, expected {spec.dtype} {spec.shape}")
        if not np.isfinite(a).all():
            raise NpzError(f"{path}: key {key!r} contains NaN or inf")
        sample[name] = a

    nb_valid = (sample["neighbors_past"] != 0).any(axis=(1, 2))  # (20,)
    sample["neighbors_valid"] = nb_valid
    sample["neighbors_past_valid"] = np.repeat(nb_valid[:, None], FIELD_BY_NAME["neighbors_past_valid"].shape[1], 1)
    sample["neighbors_future_valid"] = (sample["neighbors_future"] != 0).any(-1) & nb_valid[:, None]
    for name in ("lanes", "crosswalks", "route_lanes"):
        element = (sample[name] != 0).any(axis=(1, 2))  # (E,)
        sample[f"{name}_valid"] = np.repeat(element[:, None], sample[name].shape[1], 1)
    try:
        validate_sample(sample, where=str(path))
    except ValueError as e:
        raise NpzError(str(e)) from None

    meta = {
        "scenario_id": path.stem,
        "source": SOURCE,
        "map_name": meta_values["map_name"],
        "scenario_type": "unknown",  # the release's cache does not record the scenario type
        "split": split,
        "token": meta_values["token"],
        "group": path.stem,  # the release cache records no log, so each file is its own group
    }
    return sample, meta


def find_npz_files(src_dir: str | Path, split_from_subdirs: bool = False) -> list[tuple[Path, str]]:
    """(file, split) pairs, sorted. With ``split_from_subdirs``, ``train/`` and ``val/`` name the split."""
    src_dir = Path(src_dir)
    if not src_dir.is_dir():
        raise FileNotFoundError(f"{src_dir}: not a directory")
    if split_from_subdirs:
        subdirs = [d for d in sorted(src_dir.iterdir()) if d.is_dir()]
        if not subdirs:
            raise FileNotFoundError(f"{src_dir}: --split-from-subdirs given but it has no subdirectories")
        files = [(p, d.name) for d in subdirs for p in sorted(d.glob("*.npz"))]
    else:
        files = [(p, "train") for p in sorted(src_dir.glob("*.npz"))]
    if not files:
        raise FileNotFoundError(f"{src_dir}: no .npz files found")
    return files


def _read_or_error(item: tuple[Path, str]):
    path, split = item
    try:
        return [read_npz(path, split)], None
    except NpzError as e:
        return None, str(e)
    except CONVERSION_ERRORS as e:  # last resort: a field this reader does not check by name
        return None, conversion_error(path, e)


def import_npz_dir(
    src_dir: str | Path,
    out_dir: str | Path,
    split_from_subdirs: bool = False,
    skip_invalid: bool = False,
    workers: int = 1,
    overwrite: bool = False,
    progress: bool = True,
    split_spec: SplitSpec | None = None,
) -> SourceImportReport:
    """Convert a directory of GameFormer ``.npz`` files into a store.

    Without ``skip_invalid`` the first bad file raises NpzError and no store is written.
    ``split_spec`` splits the store into train / val by group (the file) as it is written,
    replacing the splits ``split_from_subdirs`` read.
    """
    files = find_npz_files(src_dir, split_from_subdirs)
    return run_import(files, _read_or_error, out_dir, NpzError, "import npz", skip_invalid, workers, overwrite,
                      progress, split_spec)


def sample_to_npz_arrays(sample: dict[str, np.ndarray], map_name: str, token: str) -> dict[str, np.ndarray]:
    """Contract sample -> the release's keys (masks dropped; padding is zeros by contract)."""
    arrays = {"map_name": np.array(map_name), "token": np.array(token)}
    for f in FIELDS:
        if f.npz_key:
            arrays[f.npz_key] = sample[f.name]
    return arrays


def iter_npz_exports(store: ScenarioStore) -> Iterator[tuple[str, dict[str, np.ndarray]]]:
    m = store.manifest
    for row, (map_name, token) in enumerate(zip(m["map_name"], m["token"], strict=True)):
        yield f"{map_name}_{token}.npz", sample_to_npz_arrays(store.sample(row), str(map_name), str(token))


def export_npz_dir(
    store_dir: str | Path, out_dir: str | Path, overwrite: bool = False, progress: bool = True
) -> int:
    """Write every scenario of a store as a GameFormer ``.npz`` (uncompressed, as the release).

    Files go to a temporary sibling directory that is renamed to ``out_dir`` at the end.
    With ``split`` subdirectories if the store has more than one split.
    """
    store = ScenarioStore(store_dir)
    tmp = temp_dir_beside(out_dir, overwrite)
    splits = store.manifest["split"].astype(str).to_numpy()
    by_split = len(set(splits)) > 1
    try:
        for row, (name, arrays) in enumerate(
            tqdm(iter_npz_exports(store), total=len(store), desc="export npz", disable=not progress)
        ):
            target = tmp / splits[row] if by_split else tmp
            target.mkdir(exist_ok=True)
            if (target / name).exists():
                raise FileExistsError(f"two scenarios export to {target / name}: map_name + token not unique")
            np.savez(target / name, **arrays)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    publish_dir(tmp, out_dir)
    return len(store)

"""The dataset store: one memory-mapped ``.npy`` per field, a manifest and a schema.

    data/<name>/schema.json        format version, per-field shape/dtype, counts, content hash
    data/<name>/manifest.parquet   one row per scenario (scenario_id, source, map_name, ...)
    data/<name>/<field>.npy        (num_scenarios, *field shape), memory-mapped on read

A batch is a gather along the first axis of each field, so random access never limits
training and a store larger than RAM works. A store is written into a temporary sibling
directory and renamed into place only when complete, so a crash or a rejected input never
leaves a half-written store where the user expects one.
"""

from __future__ import annotations

import hashlib
import json
import shutil
from collections.abc import Iterable, Iterator
from pathlib import Path

import numpy as np
import pandas as pd
import torch

from gradcurriculum.io import publish_dir, temp_dir_beside, write_json_atomic
from gradcurriculum.scenario.batch import ScenarioBatch
from gradcurriculum.scenario.contract import FIELDS, MANIFEST_COLUMNS, validate_sample

FORMAT_NAME = "gradcurriculum-scenario-store"
FORMAT_VERSION = 1
_HEADER_BYTES = 128  # fixed .npy header size, so rows can be appended before the count is known


class StoreError(ValueError):
    """A store on disk is missing, corrupt, or of another format version."""


def _npy_header(dtype: np.dtype, shape: tuple[int, ...]) -> bytes:
    """A NumPy format 1.0 header padded to exactly ``_HEADER_BYTES`` bytes."""
    d = {"descr": np.lib.format.dtype_to_descr(dtype), "fortran_order": False, "shape": shape}
    text = repr(d).encode("latin1")
    pad = _HEADER_BYTES - 10 - len(text) - 1
    if pad < 0:
        raise StoreError(f"shape {shape} too large for a {_HEADER_BYTES}-byte .npy header")
    return b"\x93NUMPY\x01\x00" + (_HEADER_BYTES - 10).to_bytes(2, "little") + text + b" " * pad + b"\n"


class StoreWriter:
    """Append scenarios one at a time; ``close()`` publishes the store atomically.

    >>> with StoreWriter("data/synth") as w:
    ...     w.add(sample, {"scenario_id": ..., "source": ..., ...})

    An exception inside the ``with`` block discards everything written. ``overwrite``
    replaces an existing store only once the new one is complete.
    """

    def __init__(self, out_dir: str | Path, overwrite: bool = False):
        self.out_dir = Path(out_dir)
        self._tmp = temp_dir_beside(self.out_dir, overwrite)
        self._files = {f.name: open(self._tmp / f"{f.name}.npy", "wb") for f in FIELDS}
        for fh in self._files.values():
            fh.write(b"\0" * _HEADER_BYTES)
        self._rows: list[dict[str, str]] = []
        self._ids: set[str] = set()

    def add(self, sample: dict[str, np.ndarray], meta: dict[str, str]) -> None:
        where = meta.get("scenario_id", f"scenario #{len(self._rows)}")
        validate_sample(sample, where=str(where))
        missing = [c for c in MANIFEST_COLUMNS if c not in meta]
        if missing:
            raise ValueError(f"{where}: manifest row lacks columns {missing}")
        sid = str(meta["scenario_id"])
        if sid in self._ids:
            raise ValueError(f"duplicate scenario_id {sid!r}")
        self._ids.add(sid)
        for f in FIELDS:
            self._files[f.name].write(np.ascontiguousarray(sample[f.name]).tobytes())
        self._rows.append(dict(meta))

    def __len__(self) -> int:
        return len(self._rows)

    def close(self, extra_schema: dict | None = None) -> Path:
        n = len(self._rows)
        for f in FIELDS:
            fh = self._files[f.name]
            fh.seek(0)
            fh.write(_npy_header(f.dtype, (n, *f.shape)))
            fh.close()
        manifest = pd.DataFrame(self._rows, columns=list(dict.fromkeys([*MANIFEST_COLUMNS, *self._extra_cols()])))
        for col, dtype in MANIFEST_COLUMNS.items():
            manifest[col] = manifest[col].astype(dtype)
        manifest.to_parquet(self._tmp / "manifest.parquet", index=False)
        schema = {
            "format": FORMAT_NAME,
            "format_version": FORMAT_VERSION,
            "num_scenarios": n,
            "fields": {f.name: {"shape": list(f.shape), "dtype": f.dtype.str} for f in FIELDS},
            "counts": {"split": manifest["split"].value_counts().to_dict()},
            "content_hash": content_hash(self._tmp, manifest),
            **(extra_schema or {}),
        }
        write_json_atomic(self._tmp / "schema.json", schema)
        return publish_dir(self._tmp, self.out_dir)

    def abort(self) -> None:
        for fh in self._files.values():
            fh.close()
        shutil.rmtree(self._tmp, ignore_errors=True)

    def _extra_cols(self) -> list[str]:
        return [k for row in self._rows for k in row if k not in MANIFEST_COLUMNS]

    def __enter__(self) -> StoreWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()


def write_store(
    out_dir: str | Path, items: Iterable[tuple[dict[str, np.ndarray], dict[str, str]]], overwrite: bool = False
) -> Path:
    """Write (sample, manifest row) pairs to a new store; nothing is published on error."""
    with StoreWriter(out_dir, overwrite=overwrite) as w:
        for sample, meta in items:
            w.add(sample, meta)
    return Path(out_dir)


def content_hash(root: Path, manifest: pd.DataFrame) -> str:
    """sha256 over the scenario ids and every field's bytes, in field order."""
    h = hashlib.sha256()
    h.update("\n".join(manifest["scenario_id"].astype(str)).encode())
    for f in FIELDS:
        with open(root / f"{f.name}.npy", "rb") as fh:
            fh.seek(_HEADER_BYTES)
            while chunk := fh.read(1 << 24):
                h.update(chunk)
    return h.hexdigest()


class ScenarioStore:
    """A read-only view of a store: memory-mapped fields, the manifest, batch gathers."""

    def __init__(self, root: str | Path):
        self.root = Path(root)
        schema_path = self.root / "schema.json"
        if not schema_path.is_file():
            raise StoreError(f"{self.root} is not a scenario store: {schema_path.name} is missing")
        try:
            self.schema = json.loads(schema_path.read_text())
        except json.JSONDecodeError as e:
            raise StoreError(f"{schema_path}: not valid JSON ({e})") from e
        version = self.schema.get("format_version")
        if self.schema.get("format") != FORMAT_NAME or version != FORMAT_VERSION:
            raise StoreError(
                f"{schema_path}: format {self.schema.get('format')!r} version {version!r}; this "
                f"gradcurriculum reads {FORMAT_NAME!r} version {FORMAT_VERSION}. "
                + ("Upgrade gradcurriculum to read it." if isinstance(version, int) and version > FORMAT_VERSION
                   else "Re-create the store with `gradcurriculum data` from its source.")
            )
        self.num_scenarios = int(self.schema["num_scenarios"])
        self.arrays: dict[str, np.ndarray] = {}
        for f in FIELDS:
            path = self.root / f"{f.name}.npy"
            try:
                arr = np.load(path, mmap_mode="r", allow_pickle=False)
            except (OSError, ValueError) as e:
                raise StoreError(f"{path}: cannot be read as a .npy field ({e})") from e
            expected = (self.num_scenarios, *f.shape)
            if arr.shape != expected or arr.dtype != f.dtype:
                raise StoreError(f"{path}: field {f.name!r} is {arr.dtype} {arr.shape}, expected {f.dtype} {expected}")
            self.arrays[f.name] = arr
        self.manifest = pd.read_parquet(self.root / "manifest.parquet")
        if len(self.manifest) != self.num_scenarios:
            raise StoreError(
                f"{self.root / 'manifest.parquet'}: {len(self.manifest)} rows, schema says {self.num_scenarios}"
            )
        self.scenario_ids = self.manifest["scenario_id"].astype(str).to_numpy()
        self._row_of = {sid: i for i, sid in enumerate(self.scenario_ids)}

    def __len__(self) -> int:
        return self.num_scenarios

    @property
    def content_hash(self) -> str:
        return self.schema["content_hash"]

    def rows(self, split: str | None = None) -> np.ndarray:
        """Row indices of one split (all rows if None), in store order."""
        if split is None:
            return np.arange(self.num_scenarios)
        return np.flatnonzero(self.manifest["split"].to_numpy() == split)

    def row_of(self, scenario_ids: Iterable[str]) -> np.ndarray:
        try:
            return np.array([self._row_of[s] for s in scenario_ids], dtype=np.int64)
        except KeyError as e:
            raise KeyError(f"scenario_id {e.args[0]!r} is not in store {self.root}") from None

    def sample(self, row: int) -> dict[str, np.ndarray]:
        """One scenario's arrays (copies)."""
        return {name: np.array(a[row]) for name, a in self.arrays.items()}

    def gather(self, rows: np.ndarray) -> dict[str, np.ndarray]:
        rows = np.asarray(rows, dtype=np.int64)
        order = np.argsort(rows, kind="stable")  # sorted reads are sequential on disk
        inverse = np.empty_like(order)
        inverse[order] = np.arange(len(rows))
        sorted_rows = rows[order]
        return {name: a[sorted_rows][inverse] for name, a in self.arrays.items()}

    def batch(self, rows: np.ndarray) -> ScenarioBatch:
        return ScenarioBatch.from_numpy(self.gather(rows), rows)

    def iter_batches(self, rows: np.ndarray, batch_size: int) -> Iterator[ScenarioBatch]:
        for i in range(0, len(rows), batch_size):
            yield self.batch(rows[i : i + batch_size])


class ScenarioDataset(torch.utils.data.Dataset):
    """A torch Dataset over one split of a store; items are store rows.

    ``__getitems__`` gathers a whole batch at once (one fancy-index per field), so use
    ``collate_fn=ScenarioDataset.collate`` (identity) with a batch sampler.
    """

    def __init__(self, store: ScenarioStore | str | Path, split: str | None = "train", rows: np.ndarray | None = None):
        """All rows of ``split`` (every row if None), or exactly ``rows`` (store rows) when given."""
        self.store = store if isinstance(store, ScenarioStore) else ScenarioStore(store)
        self.rows = self.store.rows(split) if rows is None else np.asarray(rows, dtype=np.int64)
        if len(self.rows) == 0:
            raise StoreError(f"{self.store.root}: no scenarios in split {split!r}")

    def __len__(self) -> int:
        return len(self.rows)

    def __getitem__(self, i: int) -> ScenarioBatch:
        return self.store.batch(self.rows[[i]])

    def __getitems__(self, indices: list[int]) -> ScenarioBatch:
        return self.store.batch(self.rows[np.asarray(indices)])

    @staticmethod
    def collate(batch: ScenarioBatch | list[ScenarioBatch]) -> ScenarioBatch:
        return batch if isinstance(batch, ScenarioBatch) else ScenarioBatch.concat(batch)


def open_store(root: str | Path) -> ScenarioStore:
    return ScenarioStore(root)

"""The dataset store: one memory-mapped ``.npy`` per field, a manifest and a schema.

    data/<name>/schema.json        format version, per-field shape/dtype, counts, content hash
    data/<name>/manifest.parquet   one row per scenario: contract.MANIFEST_COLUMNS, then any extra columns
    data/<name>/<field>.npy        (num_scenarios, *field shape), memory-mapped on read

A batch is a gather along the first axis of each field, so random access never limits
training and a store larger than RAM works. A store is written into a temporary sibling
directory and renamed into place only when complete, so a crash or a rejected input never
leaves a half-written store where the user expects one.

Reading checks everything the readers rely on (schema keys, field files, manifest columns and
types, unique ids, known splits, row counts) and raises ``StoreError`` naming the file and the
key or column. Stores written before the ``group`` column existed are read with each scenario
its own group.
"""

from __future__ import annotations

import hashlib
import json
import shutil
from collections.abc import Iterable, Iterator, Sequence
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import torch

from gradcurriculum.io import publish_dir, temp_dir_beside, write_json_atomic
from gradcurriculum.scenario.batch import ScenarioBatch
from gradcurriculum.scenario.contract import FIELDS, MANIFEST_COLUMNS, SPLITS, validate_sample
from gradcurriculum.scenario.splits import SplitSpec, assign_splits

FORMAT_NAME = "gradcurriculum-scenario-store"
FORMAT_VERSION = 1
_HEADER_BYTES = 128  # fixed .npy header size, so rows can be appended before the count is known
# A store made by ``data corrupt`` (scenario/corrupt.py): its bool manifest column and its schema block,
# which every derived store keeps; the block's ``corrupted_by_split`` is recounted on each write.
CORRUPTED_COLUMN = "corrupted"
CORRUPTION_KEY = "corruption"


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

    def __init__(self, out_dir: str | Path, overwrite: bool = False, split: SplitSpec | None = None,
                 extra_schema: dict | None = None):
        """``split``, when given, reassigns every row's split at ``close()`` (``scenario.splits``),
        by group, so the rows' own ``split`` values are ignored. ``extra_schema`` goes into schema.json."""
        self.out_dir = Path(out_dir)
        self.split = split
        self.extra_schema = extra_schema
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
        """Finish the field files, write manifest and schema, publish; on any error discard everything."""
        try:
            n = len(self._rows)
            for f in FIELDS:
                fh = self._files[f.name]
                fh.seek(0)
                fh.write(_npy_header(f.dtype, (n, *f.shape)))
                fh.close()
            columns = list(dict.fromkeys([*MANIFEST_COLUMNS, *self._extra_cols()]))
            manifest = pd.DataFrame(self._rows, columns=columns)
            return _finish_store(self._tmp, self.out_dir, manifest, self.split,
                                 {**(self.extra_schema or {}), **(extra_schema or {})})
        except BaseException:
            self.abort()
            raise

    def abort(self) -> None:
        """Discard everything written (also after a failed ``close``)."""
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


def _finish_store(tmp: Path, out_dir: Path, manifest: pd.DataFrame, split: SplitSpec | None,
                  extra_schema: dict | None) -> Path:
    """Write manifest and schema into ``tmp`` (whose field files are complete) and publish it."""
    if split is not None:
        manifest["split"] = assign_splits(manifest, split)
    for col, dtype in MANIFEST_COLUMNS.items():
        manifest[col] = manifest[col].astype(dtype)
    manifest.to_parquet(tmp / "manifest.parquet", index=False)
    corruption = (extra_schema or {}).get(CORRUPTION_KEY)
    if isinstance(corruption, dict) and CORRUPTED_COLUMN in manifest.columns:  # this store's rows, not its source's
        hit = manifest[CORRUPTED_COLUMN].fillna(False).to_numpy(dtype=bool)
        by_split = manifest["split"][hit].value_counts().sort_index()
        extra_schema = {**extra_schema, CORRUPTION_KEY: {**corruption, "corrupted_by_split":
                                                         {str(k): int(v) for k, v in by_split.items()}}}
    schema = {
        "format": FORMAT_NAME,
        "format_version": FORMAT_VERSION,
        "num_scenarios": len(manifest),
        "fields": {f.name: {"shape": list(f.shape), "dtype": f.dtype.str} for f in FIELDS},
        "counts": {"split": manifest["split"].value_counts().to_dict()},
        "content_hash": content_hash(tmp, manifest),
        "content_hash_version": CONTENT_HASH_VERSION,
        **(extra_schema or {}),
    }
    write_json_atomic(tmp / "schema.json", schema)
    return publish_dir(tmp, out_dir)


def write_rows_of(
    out_dir: str | Path,
    parts: Sequence[tuple[ScenarioStore, np.ndarray]],
    manifest: pd.DataFrame,
    overwrite: bool = False,
    split: SplitSpec | None = None,
    extra_schema: dict | None = None,
    chunk_rows: int = 256,
    replace: dict[str, tuple[np.ndarray, np.ndarray]] | None = None,
) -> Path:
    """A new store of the given rows of open stores, concatenated in order; field bytes are copied as is.

    ``manifest`` holds one row per copied row, in the same order (split, merge and filter
    build it from the sources' manifests, so extra columns survive). ``replace`` maps a field
    to (output rows, their new values (len(rows), *shape)) written instead of the copied bytes
    (``data corrupt``). Published atomically.
    """
    out_dir = Path(out_dir)
    n = sum(len(rows) for _, rows in parts)
    if len(manifest) != n:
        raise ValueError(f"{out_dir}: {len(manifest)} manifest rows for {n} scenario rows")
    ids = manifest["scenario_id"].astype(str)
    if ids.duplicated().any():
        raise ValueError(f"{out_dir}: duplicate scenario_id {ids[ids.duplicated()].iloc[0]!r}")
    tmp = temp_dir_beside(out_dir, overwrite)
    try:
        for f in FIELDS:
            at, values = (replace or {}).get(f.name, (np.zeros(0, np.int64), None))
            at = np.asarray(at, dtype=np.int64)
            with open(tmp / f"{f.name}.npy", "wb") as fh:
                fh.write(_npy_header(f.dtype, (n, *f.shape)))
                start = 0  # output row of the chunk's first row
                for store, rows in parts:
                    rows = np.asarray(rows, dtype=np.int64)
                    for i in range(0, len(rows), chunk_rows):
                        chunk = store.arrays[f.name][rows[i : i + chunk_rows]]  # a copy (fancy index)
                        hit = (at >= start) & (at < start + len(chunk))
                        if hit.any():
                            chunk[at[hit] - start] = values[hit]
                        fh.write(np.ascontiguousarray(chunk, dtype=f.dtype).tobytes())
                        start += len(chunk)
        return _finish_store(tmp, out_dir, manifest.reset_index(drop=True), split, extra_schema)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def write_store(
    out_dir: str | Path, items: Iterable[tuple[dict[str, np.ndarray], dict[str, str]]], overwrite: bool = False
) -> Path:
    """Write (sample, manifest row) pairs to a new store; nothing is published on error."""
    with StoreWriter(out_dir, overwrite=overwrite) as w:
        for sample, meta in items:
            w.add(sample, meta)
    return Path(out_dir)


# Version 2 also covers each row's split, so a re-split store hashes differently (score files,
# checkpoints and grid records are keyed by the hash). Version 1 (stores without
# ``content_hash_version`` in their schema) covered the ids and the field bytes only.
CONTENT_HASH_VERSION = 2


def content_hash(root: Path, manifest: pd.DataFrame, version: int = CONTENT_HASH_VERSION) -> str:
    """sha256 over one ``scenario_id<TAB>split`` line per row (v1: the ids), then every field's bytes."""
    h = hashlib.sha256()
    ids = manifest["scenario_id"].astype(str)
    lines = ids if version == 1 else ids + "\t" + manifest["split"].astype(str)
    h.update("\n".join(lines).encode())
    for f in FIELDS:
        with open(root / f"{f.name}.npy", "rb") as fh:
            fh.seek(_HEADER_BYTES)
            while chunk := fh.read(1 << 24):
                h.update(chunk)
    return h.hexdigest()


class ScenarioStore:
    """A read-only view of a store: memory-mapped fields, the manifest, batch gathers."""

    def __init__(self, root: str | Path):
        """Open and check a store: every problem raises ``StoreError`` naming the file and key/column."""
        self.root = Path(root)
        self.schema = _read_schema(self.root)
        self.num_scenarios = self.schema["num_scenarios"]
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
        self.manifest, self.group_missing = _read_manifest(self.root / "manifest.parquet", self.num_scenarios)
        self.scenario_ids = self.manifest["scenario_id"].astype(str).to_numpy()
        self._row_of = {sid: i for i, sid in enumerate(self.scenario_ids)}

    @property
    def extra_columns(self) -> list[str]:
        """Manifest columns beyond the contract's (kept by every reader and derived store)."""
        return [c for c in self.manifest.columns if c not in MANIFEST_COLUMNS]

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

    def gather(self, rows: np.ndarray, fields: tuple[str, ...] | None = None) -> dict[str, np.ndarray]:
        """``rows`` of every field (or of ``fields`` only), in the order given."""
        rows = np.asarray(rows, dtype=np.int64)
        order = np.argsort(rows, kind="stable")  # sorted reads are sequential on disk
        inverse = np.empty_like(order)
        inverse[order] = np.arange(len(rows))
        sorted_rows = rows[order]
        arrays = self.arrays if fields is None else {name: self.arrays[name] for name in fields}
        return {name: a[sorted_rows][inverse] for name, a in arrays.items()}

    def batch(self, rows: np.ndarray) -> ScenarioBatch:
        return ScenarioBatch.from_numpy(self.gather(rows), rows)

    def iter_batches(self, rows: np.ndarray, batch_size: int) -> Iterator[ScenarioBatch]:
        for i in range(0, len(rows), batch_size):
            yield self.batch(rows[i : i + batch_size])


# Keys every schema.json must hold (what the reader and the content hash rely on).
SCHEMA_KEYS = ("format", "format_version", "num_scenarios", "fields", "content_hash")


def _read_schema(root: Path) -> dict:
    path = root / "schema.json"
    if not path.is_file():
        raise StoreError(f"{root} is not a scenario store: {path.name} is missing")
    try:
        schema = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise StoreError(f"{path}: not valid JSON ({e})") from e
    if not isinstance(schema, dict):
        raise StoreError(f"{path}: expected a JSON object, got {type(schema).__name__}")
    version = schema.get("format_version")
    if "format" in schema and "format_version" in schema and (
        schema["format"] != FORMAT_NAME or version != FORMAT_VERSION
    ):
        raise StoreError(
            f"{path}: format {schema['format']!r} version {version!r}; this "
            f"gradcurriculum reads {FORMAT_NAME!r} version {FORMAT_VERSION}. "
            + ("Upgrade gradcurriculum to read it." if isinstance(version, int) and version > FORMAT_VERSION
               else "Re-create the store with `gradcurriculum data` from its source.")
        )
    missing = [k for k in SCHEMA_KEYS if k not in schema]
    if missing:
        raise StoreError(f"{path}: missing key(s) {', '.join(map(repr, missing))} (expected {', '.join(SCHEMA_KEYS)})")
    n = schema["num_scenarios"]
    if not isinstance(n, int) or isinstance(n, bool) or n < 0:
        raise StoreError(f"{path}: key 'num_scenarios' is {n!r}, expected a non-negative integer")
    if not isinstance(schema["content_hash"], str):
        raise StoreError(f"{path}: key 'content_hash' is {schema['content_hash']!r}, expected a hex string")
    fields = schema["fields"]
    if not isinstance(fields, dict):
        raise StoreError(f"{path}: key 'fields' is {type(fields).__name__}, expected an object of field specs")
    for f in FIELDS:
        expected = {"shape": list(f.shape), "dtype": f.dtype.str}
        if fields.get(f.name) != expected:
            raise StoreError(f"{path}: fields.{f.name} is {fields.get(f.name)!r}, expected {expected}")
    return schema


def _is_strings(col: pd.Series) -> bool:
    """A string column: a pandas string dtype, or object holding only str (and missing values)."""
    if isinstance(col.dtype, pd.StringDtype):
        return True
    return col.dtype == object and all(isinstance(v, str) for v in col.dropna())


def _read_manifest(path: Path, num_scenarios: int) -> tuple[pd.DataFrame, bool]:
    """The manifest, checked; ``group`` filled with scenario_id when missing (older stores)."""
    if not path.is_file():
        raise StoreError(f"{path}: the manifest is missing")
    try:
        manifest = pd.read_parquet(path)
    except (OSError, ValueError, pa.ArrowException) as e:
        raise StoreError(f"{path}: cannot be read as a parquet manifest ({e})") from e
    group_missing = "group" not in manifest.columns and "scenario_id" in manifest.columns
    if group_missing:  # written before the column existed: each scenario is its own group
        manifest["group"] = manifest["scenario_id"]
    missing = [c for c in MANIFEST_COLUMNS if c not in manifest.columns]
    if missing:
        raise StoreError(f"{path}: missing required column(s) {', '.join(map(repr, missing))}")
    for col in MANIFEST_COLUMNS:  # all "string" in the contract
        if not _is_strings(manifest[col]):
            raise StoreError(f"{path}: column {col!r} is {manifest[col].dtype}, expected strings")
        manifest[col] = manifest[col].astype(MANIFEST_COLUMNS[col])
    if len(manifest) != num_scenarios:
        raise StoreError(f"{path}: {len(manifest)} rows, schema.json says num_scenarios={num_scenarios}")
    ids = manifest["scenario_id"]
    if ids.isna().any():
        raise StoreError(f"{path}: column 'scenario_id' is empty at row {int(np.flatnonzero(ids.isna())[0])}")
    dup = ids[ids.duplicated(keep=False)]
    if len(dup):
        first = dup.iloc[0]
        rows = np.flatnonzero((ids == first).to_numpy()).tolist()
        raise StoreError(f"{path}: column 'scenario_id' repeats {first!r} (rows {rows}); ids must be unique")
    bad = ~manifest["split"].isin(SPLITS)
    if bad.any():
        value = manifest["split"][bad].iloc[0]
        raise StoreError(
            f"{path}: column 'split' holds {value!r} ({int(bad.sum())} rows), expected one of {', '.join(SPLITS)}"
        )
    return manifest, group_missing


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


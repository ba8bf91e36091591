"""Score files: one parquet table per valuation, keyed by ``scenario_id``, with its provenance.

    scores/<name>.parquet
        scenario_id   string   stable id from the store manifest (never a row position)
        score         float64  the raw value (its meaning is in ``direction``)
        score_norm    float64  min-max of ``score`` to [0, 1] over the scored scenarios
        ...           float64  method-specific columns (metadata features, loss terms, per-checkpoint TracIn)

The provenance (method, direction, engine, checkpoints and their sha256, dataset content
hash, parameter subset, validation filter, wall time, ...) is JSON in the parquet schema
metadata under the key ``gradcurriculum``, so it travels with the file.

``read_scores(path)`` checks the file itself and raises ``ScoreFileError`` (a ``ScoreError``,
so a ``ValueError``) naming the file and the key or column: not parquet, the metadata missing
or not a JSON object, another ``format_version``, a required column (``REQUIRED_COLUMNS``)
missing, null or duplicate ``scenario_id``s, a non-numeric or NaN/inf ``score`` or
``score_norm``, a ``score_norm`` outside [0, 1]. So whatever feeds ``score_norm`` to a
curriculum gets checked values. ``load_scores(path, store)`` is the only way downstream code
should read a score file: on top of that it rejects files whose ids do not cover the store's
split exactly (naming missing and extra ids).
"""

from __future__ import annotations

import hashlib
import json
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from gradcurriculum.io import write_bytes_atomic

META_KEY = b"gradcurriculum"
SCORE_FORMAT_VERSION = 1


REQUIRED_COLUMNS = ("scenario_id", "score", "score_norm")


class ScoreError(ValueError):
    """A score table is invalid (NaN, constant, duplicate ids) or does not match a store."""


class ScoreFileError(ScoreError):
    """A score file cannot be read or fails its checks; the message names the file and the key or column."""


@dataclass
class ScoreTable:
    """Scores of one valuation: ``frame`` has ``scenario_id``, ``score``, ``score_norm`` (+ extras)."""

    frame: pd.DataFrame
    meta: dict = field(default_factory=dict)

    @property
    def method(self) -> str:
        return str(self.meta.get("method", "?"))

    @property
    def ids(self) -> np.ndarray:
        return self.frame["scenario_id"].astype(str).to_numpy()

    def series(self, column: str = "score") -> pd.Series:
        """One column indexed by ``scenario_id``."""
        return pd.Series(self.frame[column].to_numpy(), index=self.ids, name=column)

    def __len__(self) -> int:
        return len(self.frame)


def min_max(values: np.ndarray, constant: str = "error", what: str = "scores") -> np.ndarray:
    """Min-max normalise to [0, 1]. A constant input is an error, or 0.5 everywhere with ``constant='uniform'``."""
    values = np.asarray(values, dtype=np.float64)
    if values.size == 0:
        raise ScoreError(f"no {what} to normalise")
    lo, hi = float(values.min()), float(values.max())
    if not hi > lo:
        if constant == "uniform":
            return np.full(values.shape, 0.5)
        raise ScoreError(
            f"all {values.size} {what} are equal ({lo!r}); min-max normalisation is undefined. "
            "Pass constant='uniform' (--constant uniform) to give every scenario score_norm = 0.5."
        )
    return (values - lo) / (hi - lo)


def make_table(
    scenario_ids, scores, meta: dict, extra: dict[str, np.ndarray] | None = None, constant: str = "error"
) -> ScoreTable:
    """Build a checked table: unique ids, finite scores, ``score_norm`` by min-max."""
    ids = np.asarray(scenario_ids).astype(str)
    scores = np.asarray(scores, dtype=np.float64)
    if ids.shape != scores.shape:
        raise ScoreError(f"{len(ids)} ids but {scores.shape} scores")
    check_scores(ids, scores, where=meta.get("method", "scores"))
    frame = pd.DataFrame({"scenario_id": pd.array(ids, dtype="string"), "score": scores})
    frame["score_norm"] = min_max(scores, constant)
    for name, col in (extra or {}).items():
        frame[name] = np.asarray(col)
    normalisation = "min-max" if np.ptp(scores) > 0 else "uniform fallback (constant scores)"
    meta = {"format_version": SCORE_FORMAT_VERSION, **meta, "normalisation": normalisation}
    return ScoreTable(frame, meta)


def check_scores(ids: np.ndarray, scores: np.ndarray, where: str = "scores") -> None:
    dup = pd.Index(ids)[pd.Index(ids).duplicated()].unique()
    if len(dup):
        raise ScoreError(f"{where}: {len(dup)} duplicate scenario_id(s), e.g. {list(dup[:5])}")
    bad = ~np.isfinite(scores)
    if bad.any():
        raise ScoreError(f"{where}: {int(bad.sum())} NaN/inf score(s), e.g. for {list(ids[bad][:5])}")


# --- files -------------------------------------------------------------------------------


def write_scores(table: ScoreTable, path: str | Path) -> Path:
    """Write atomically (temporary sibling + rename): a reader never sees a half-written file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    arrow = pa.Table.from_pandas(table.frame, preserve_index=False)
    meta = dict(arrow.schema.metadata or {})
    meta[META_KEY] = json.dumps(table.meta, default=str).encode()
    arrow = arrow.replace_schema_metadata(meta)
    buffer = pa.BufferOutputStream()
    pq.write_table(arrow, buffer)
    return write_bytes_atomic(path, buffer.getvalue().to_pybytes())


def read_scores(path: str | Path) -> ScoreTable:
    """Read and check a score file, without a store (see the module docstring and ``load_scores``)."""
    path = Path(path)
    if not path.is_file():
        raise ScoreFileError(f"{path}: no such score file")
    try:
        arrow = pq.read_table(path)
        frame = arrow.to_pandas()
    except (OSError, pa.ArrowException) as e:
        raise ScoreFileError(f"{path}: not a parquet score file ({e})") from e
    meta = _read_meta(path, arrow.schema.metadata or {})
    missing = [c for c in REQUIRED_COLUMNS if c not in frame.columns]
    if missing:
        raise ScoreFileError(f"{path}: column {missing[0]!r} is missing; expected columns {list(REQUIRED_COLUMNS)} "
                             f"(has {list(frame.columns)})")
    ids = frame["scenario_id"]
    if ids.isna().any() or (ids.astype(str) == "").any():
        raise ScoreFileError(f"{path}: column 'scenario_id' has {int(ids.isna().sum() + (ids.astype(str) == '').sum())}"
                             " null or empty id(s); expected a non-empty id per row")
    frame["scenario_id"] = ids.astype("string")
    dup = pd.Index(frame["scenario_id"].astype(str))
    dup = dup[dup.duplicated()].unique()
    if len(dup):
        raise ScoreFileError(f"{path}: column 'scenario_id' has {len(dup)} duplicate id(s), e.g. {list(dup[:5])}; "
                             "expected unique ids")
    ids = frame["scenario_id"].astype(str).to_numpy()
    for col, bounds in (("score", None), ("score_norm", (0.0, 1.0))):
        frame[col] = _numeric_column(path, frame[col], col, ids, bounds)
    return ScoreTable(frame, meta)


def _read_meta(path: Path, schema_meta: dict) -> dict:
    """The provenance JSON, checked: present, a JSON object, this ``format_version``."""
    raw = schema_meta.get(META_KEY)
    key = META_KEY.decode()
    if raw is None:
        raise ScoreFileError(f"{path}: parquet metadata key {key!r} is missing; not a gradcurriculum score file")
    try:
        meta = json.loads(raw)
    except ValueError as e:  # JSONDecodeError and UnicodeDecodeError
        raise ScoreFileError(f"{path}: parquet metadata key {key!r} is not valid JSON ({e})") from e
    if not isinstance(meta, dict):
        raise ScoreFileError(f"{path}: parquet metadata key {key!r} is a JSON {type(meta).__name__}; "
                             "expected an object")
    version = meta.get("format_version")
    if version is None:
        raise ScoreFileError(f"{path}: metadata key 'format_version' is missing; expected {SCORE_FORMAT_VERSION}")
    if type(version) is not int or version != SCORE_FORMAT_VERSION:
        raise ScoreFileError(f"{path}: metadata key 'format_version' is {version!r}; this version reads format "
                             f"{SCORE_FORMAT_VERSION} only")
    return meta


def _numeric_column(path: Path, col: pd.Series, name: str, ids: np.ndarray,
                    bounds: tuple[float, float] | None) -> np.ndarray:
    """``col`` as float64, or a ScoreFileError naming file, column and a few offending ids."""
    if not pd.api.types.is_numeric_dtype(col) or pd.api.types.is_bool_dtype(col):
        raise ScoreFileError(f"{path}: column {name!r} has dtype {col.dtype}; expected float64")
    values = col.to_numpy(dtype=np.float64, na_value=np.nan)
    bad = ~np.isfinite(values)
    if bad.any():
        raise ScoreFileError(f"{path}: column {name!r} has {int(bad.sum())} NaN/inf value(s), e.g. for "
                             f"{list(ids[bad][:5])}; expected finite numbers")
    if bounds is not None:
        lo, hi = bounds
        out = (values < lo) | (values > hi)
        if out.any():
            raise ScoreFileError(f"{path}: column {name!r} has {int(out.sum())} value(s) outside [{lo:g}, {hi:g}], "
                                 f"e.g. {values[out][:3].tolist()} for {list(ids[out][:3])}")
    return values


def coverage_error(ids, expected, where: str, expected_what: str) -> str | None:
    """None if ``ids`` and ``expected`` are the same set, else a message naming a few of each side."""
    have, want = set(map(str, ids)), set(map(str, expected))
    missing, extra = sorted(want - have), sorted(have - want)
    if not missing and not extra:
        return None
    return (
        f"{where} does not cover {expected_what} exactly: {len(missing)} missing id(s)"
        + (f" (e.g. {missing[:5]})" if missing else "")
        + f", {len(extra)} extra id(s)" + (f" (e.g. {extra[:5]})" if extra else "")
    )


def load_scores(path: str | Path, store=None, split: str | None = "train") -> ScoreTable:
    """Read a score file and, given a store, check it covers that split exactly; rows come in store order."""
    table = read_scores(path)
    if store is None:
        return table
    rows = store.rows(split)
    expected = store.scenario_ids[rows]
    msg = coverage_error(table.ids, expected, str(path), f"split {split!r} of store {store.root} ({len(rows)} ids)")
    if msg:
        shard = table.meta.get("shard")
        if shard:
            msg += f"; it is shard {shard}: merge the shards first (`gradcurriculum score merge`)"
        raise ScoreError(msg)
    stored_hash = table.meta.get("dataset_hash")
    if stored_hash and stored_hash != store.content_hash:
        warnings.warn(
            f"{path} was computed on dataset {stored_hash[:12]}..., the store is {store.content_hash[:12]}...; "
            "the ids match but the data differ", stacklevel=2)
    order = pd.Index(table.ids).get_indexer(expected)
    return ScoreTable(table.frame.iloc[order].reset_index(drop=True), table.meta)


def export_csv(table: ScoreTable, path: str | Path) -> Path:
    """The table as CSV, with the provenance as ``# key: value`` header lines."""
    from gradcurriculum.io import write_text_atomic

    header = "".join(f"# {k}: {json.dumps(v, default=str)}\n" for k, v in table.meta.items())
    return write_text_atomic(path, header + table.frame.to_csv(index=False))


def file_sha256(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        while chunk := fh.read(1 << 22):
            h.update(chunk)
    return h.hexdigest()

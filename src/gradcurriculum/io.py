"""Atomic file and directory writes: nothing the user has is lost or left half-written.

The one rule for everything the package writes:

- derived outputs (figures, tables, GIFs, reports, score files, JSON summaries) are written to a
  temporary name beside the target and renamed into place, replacing what was there whole, so re-running
  ``demo``, ``report`` or any verb that writes them keeps working and an interrupted run leaves the old
  file (or nothing), never half of one;
- stores (and other directories a user built with a long run) are built in a temporary directory beside
  the target and published whole with ``publish_dir``, and replace an existing non-empty directory only
  with ``--overwrite`` (``temp_dir_beside(..., overwrite=...)`` enforces it).

Helpers: ``write_bytes_atomic`` / ``write_text_atomic`` / ``write_json_atomic`` for bytes and text,
``write_table_atomic`` for a DataFrame (parquet or csv by suffix), ``save_figure_atomic`` for a matplotlib
figure, ``atomic_path`` for any writer that wants a path of its own (e.g. an animation writer), and
``temp_dir_beside`` + ``publish_dir`` for directories.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path


def temp_dir_beside(out_dir: str | Path, overwrite: bool = False) -> Path:
    """A fresh temporary directory next to ``out_dir`` (same filesystem, so rename is atomic).

    Refuses a non-empty ``out_dir`` unless ``overwrite``.
    """
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise FileExistsError(f"{out_dir} exists and is not a directory")
    if out_dir.exists() and any(out_dir.iterdir()) and not overwrite:
        raise FileExistsError(f"{out_dir} exists and is not empty; pass overwrite (--overwrite) to replace it")
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    return Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.tmp-", dir=out_dir.parent))


def publish_dir(tmp: Path, out_dir: str | Path) -> Path:
    """Move a completed temporary directory to ``out_dir``, replacing what is there last."""
    out_dir = Path(out_dir)
    if out_dir.exists():
        old = out_dir.with_name(f".{out_dir.name}.old-{os.getpid()}")
        os.replace(out_dir, old)
        os.replace(tmp, out_dir)
        shutil.rmtree(old)
    else:
        os.replace(tmp, out_dir)
    return out_dir


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def write_bytes_atomic(path: str | Path, data: bytes) -> Path:
    """Write ``data`` to a temporary file beside ``path``, then rename it into place.

    The file gets the usual permissions (0666 minus the umask), not mkstemp's 0600.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
        os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def write_text_atomic(path: str | Path, text: str) -> Path:
    return write_bytes_atomic(path, text.encode())


def write_json_atomic(path: str | Path, obj) -> Path:
    return write_text_atomic(path, json.dumps(obj, indent=2) + "\n")


@contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path beside ``path`` (same suffix, so writers that infer the format from it work);
    on a clean exit it is renamed to ``path``, on an error it is removed and ``path`` is left as it was."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=path.suffix, dir=path.parent)
    os.close(fd)
    tmp = Path(tmp)
    try:
        yield tmp
        os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def write_table_atomic(df, path: str | Path) -> Path:
    """Write a DataFrame to ``path`` as parquet (``.parquet``) or csv (anything else, without the index)."""
    path = Path(path)
    with atomic_path(path) as tmp:
        if path.suffix == ".parquet":
            df.to_parquet(tmp, index=False)
        else:
            df.to_csv(tmp, index=False)
    return path


def save_figure_atomic(fig, path: str | Path, **savefig_kwargs) -> Path:
    """``fig.savefig(path, **savefig_kwargs)`` through a temporary file (format from the suffix)."""
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, **savefig_kwargs)
    return path

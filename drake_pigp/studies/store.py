"""Results on disk: one JSON file per job, ``<directory>/<job.key>.json``, written atomically.

A record is written the moment its job finishes, to a temporary file in the same directory that
is flushed, ``fsync``-ed and renamed over the final name with :func:`os.replace` (atomic on
POSIX file systems). A study killed at any instant therefore leaves every finished job's file complete
and no half-written one under a final name; at worst a hidden ``.<key>.*.tmp`` file remains,
which nothing reads.

A record::

    {"format": 1, "key": ..., "name": ..., "params": {...}, "seed": 3,
     "status": "ok", "result": {"rms": 0.01, ...}, "elapsed_s": 1.7}

or, for a job that raised, ``"status": "failed"`` with ``"error"`` (the exception's one-line
summary) and ``"traceback"`` (the worker's full traceback) in place of ``"result"``. NaN and
infinities in results are written as Python's ``json`` writes them (``NaN``, ``Infinity``).

Corrupt files: a file that does not parse, lacks the fields above or describes another job is
*corrupt*. :func:`~drake_pigp.studies.run_study` warns, naming the file, and recomputes the job
(the job is deterministic in its params and seed, so nothing is lost by recomputing it);
:func:`~drake_pigp.studies.collect` raises a ``ValueError`` naming the file, since a table must
not silently miss or invent a row.
"""

from __future__ import annotations

import json
import os
import pathlib
import tempfile
from collections.abc import Mapping

import numpy as np

from drake_pigp.studies.jobs import Job

__all__ = ["FORMAT_VERSION", "ResultStore", "CorruptResultError", "as_result"]

FORMAT_VERSION = 1


class CorruptResultError(ValueError):
    """A result file that cannot be read back as its job's record; the message names the file."""


def as_result(value) -> dict:
    """Check a job function's return value: a flat mapping of str to JSON scalars.

    NumPy scalars (and 0-d arrays) become Python numbers. Raises ``TypeError`` naming the entry
    for anything else (arrays, nested mappings), so the failure is recorded as the job's.
    """
    if not isinstance(value, Mapping):
        raise TypeError(f"job result: expected a flat mapping of names to numbers, found {type(value).__name__}")
    result = {}
    for name, entry in value.items():
        if not isinstance(name, str):
            raise TypeError(f"job result: expected string names, found {name!r}")
        if isinstance(entry, np.ndarray) and entry.ndim == 0:
            entry = entry[()]
        if isinstance(entry, np.generic):
            entry = entry.item()
        if not isinstance(entry, (bool, int, float, str, type(None))):
            raise TypeError(
                f"job result[{name!r}]: expected a number, str, bool or None, found {type(entry).__name__}"
                " (store arrays in a file of their own and return its figures)"
            )
        result[name] = entry
    return result


def _same_json(a, b):
    """``a == b`` after a JSON round trip of ``a`` (tuples read back as lists)."""
    return json.loads(json.dumps(a)) == b


class ResultStore:
    """The result files of one study directory (created if missing)."""

    def __init__(self, directory):
        self.directory = pathlib.Path(directory)
        self.directory.mkdir(parents=True, exist_ok=True)

    def path(self, job: Job) -> pathlib.Path:
        return self.directory / f"{job.key}.json"

    def write_ok(self, job: Job, result: Mapping, elapsed_s: float) -> pathlib.Path:
        record = {"format": FORMAT_VERSION, **job.describe(), "status": "ok",
                  "result": dict(result), "elapsed_s": float(elapsed_s)}
        return self._write(job, record)

    def write_failed(self, job: Job, error: str, traceback: str, elapsed_s: float | None = None) -> pathlib.Path:
        record = {"format": FORMAT_VERSION, **job.describe(), "status": "failed",
                  "error": error, "traceback": traceback,
                  "elapsed_s": None if elapsed_s is None else float(elapsed_s)}
        return self._write(job, record)

    def _write(self, job, record):
        path = self.path(job)
        text = json.dumps(record, indent=1)
        handle, temp = tempfile.mkstemp(dir=self.directory, prefix=f".{job.key}.", suffix=".tmp")
        try:
            with os.fdopen(handle, "w") as file:
                file.write(text)
                file.flush()
                os.fsync(file.fileno())
            os.replace(temp, path)
        except BaseException:
            pathlib.Path(temp).unlink(missing_ok=True)
            raise
        return path

    def read(self, job: Job) -> dict | None:
        """The job's record, ``None`` if it has no file; ``CorruptResultError`` naming a bad file."""
        path = self.path(job)
        try:
            text = path.read_text()
        except FileNotFoundError:
            return None
        try:
            record = json.loads(text)
        except ValueError as error:
            raise CorruptResultError(f"{path}: result file is not valid JSON ({error})") from None
        if not isinstance(record, dict) or record.get("status") not in ("ok", "failed"):
            raise CorruptResultError(f"{path}: result file has no 'status' of 'ok' or 'failed'")
        if record.get("format") != FORMAT_VERSION:
            raise CorruptResultError(
                f"{path}: result file format {record.get('format')!r}, expected {FORMAT_VERSION}")
        for field, value in job.describe().items():
            if not _same_json(value, record.get(field)):
                raise CorruptResultError(
                    f"{path}: result file records {field}={record.get(field)!r}, its job has {value!r}")
        if record["status"] == "ok" and not isinstance(record.get("result"), dict):
            raise CorruptResultError(f"{path}: result file has status 'ok' but no 'result' mapping")
        return record

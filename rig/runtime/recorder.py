"""HDF5 run files: one file per run, written incrementally (minimal first version).

The schema is in ``docs/hdf5.md``. Per-tick datasets are chunked and resizable
along their first axis; root attributes describe the run. Nested values (dicts,
lists) are stored as JSON strings so that any HDF5 reader can show them.
"""

from __future__ import annotations

import datetime as _dt
import json
import secrets
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from rig import __version__

RUN_STATUSES = ("running", "completed", "stopped", "faulted")


def new_run_id(now: _dt.datetime | None = None) -> str:
    """A sortable, unique run id: UTC start time plus a short random suffix."""
    now = now or _dt.datetime.now(_dt.UTC)
    return now.strftime("%Y%m%dT%H%M%S") + f"-{now.microsecond // 1000:03d}-" + secrets.token_hex(2)


def _attr_value(value: Any) -> Any:
    if value is None:
        return ""
    if isinstance(value, bool | int | float | str | np.integer | np.floating):
        return value
    if isinstance(value, np.ndarray):
        return value
    if isinstance(value, list | tuple) and all(isinstance(v, int | float) for v in value):
        return np.asarray(value, dtype=float)
    return json.dumps(value, default=float)


def write_attrs(h5: h5py.File | h5py.Group, attrs: Mapping[str, Any]) -> None:
    """Write attributes, JSON-encoding nested values (see module docstring)."""
    for key, value in attrs.items():
        h5.attrs[key] = _attr_value(value)


class RunRecorder:
    """Writes one run to ``<runs_dir>/<run_id>.h5``.

    Usage: create, :meth:`append` blocks of per-tick rows, :meth:`close` with the
    final status. ``status`` is ``running`` in the file until :meth:`close`.
    """

    def __init__(self, runs_dir: str | Path, attrs: Mapping[str, Any], run_id: str | None = None) -> None:
        self.runs_dir = Path(runs_dir)
        self.runs_dir.mkdir(parents=True, exist_ok=True)
        self.run_id = run_id or new_run_id()
        self.path = self.runs_dir / f"{self.run_id}.h5"
        self._h5 = h5py.File(self.path, "w")
        write_attrs(self._h5, attrs)
        write_attrs(
            self._h5,
            {
                "run_id": self.run_id,
                "software_version": __version__,
                "start_time": _dt.datetime.now(_dt.UTC).isoformat(),
                "status": "running",
                "fault_reason": "",
            },
        )
        self._h5.flush()

    def append(self, block: Mapping[str, np.ndarray]) -> None:
        """Append rows to per-tick datasets (created on first use, first axis = ticks)."""
        for name, data in block.items():
            arr = np.asarray(data)
            if name not in self._h5:
                self._h5.create_dataset(
                    name,
                    data=arr,
                    maxshape=(None, *arr.shape[1:]),
                    chunks=(max(1, min(4096, max(len(arr), 1))), *arr.shape[1:]),
                )
            else:
                ds = self._h5[name]
                n = ds.shape[0]
                ds.resize(n + len(arr), axis=0)
                ds[n:] = arr
        self._h5.flush()

    def close(
        self,
        status: str,
        fault_reason: str | None = None,
        metrics: Mapping[str, Any] | None = None,
        link: Mapping[str, int] | None = None,
        extra_attrs: Mapping[str, Any] | None = None,
    ) -> Path:
        """Write the final attributes and close the file; returns its path."""
        if status not in RUN_STATUSES[1:]:
            raise ValueError(f"final status must be one of {RUN_STATUSES[1:]}, got {status!r}")
        attrs: dict[str, Any] = {
            "status": status,
            "fault_reason": fault_reason or "",
            "end_time": _dt.datetime.now(_dt.UTC).isoformat(),
        }
        if metrics is not None:
            attrs["metrics"] = dict(metrics)
        if link is not None:
            attrs["link"] = dict(link)
        if extra_attrs:
            attrs.update(extra_attrs)
        write_attrs(self._h5, attrs)
        self._h5.close()
        return self.path

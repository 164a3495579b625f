"""Stored runs: list, open, metrics and CSV export of the HDF5 files in a runs directory.

A run's listed status is the file's ``status`` attribute, with two cases the
file alone cannot say:

- ``running``: the file is locked by the HDF5 writer (a second open fails with
  errno 11), or this process is writing it;
- ``interrupted``: the file says ``running`` but nobody holds it: the writer
  died (killed, power cut) before it could write the final status. The data up
  to its last flush (<= 0.5 s before) is in the file.

Listing never raises on a bad file: it is listed as ``unreadable`` with the error.
"""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from rig.errors import RigInputError
from rig.runtime.recorder import writing_paths

#: Default runs directory.
DEFAULT_RUNS_DIR = Path("runs")
#: Listed statuses: the file's four, plus the two that only a reader can tell.
LISTED_STATUSES = ("running", "completed", "stopped", "faulted", "interrupted", "unreadable")


def decode_attr(value: Any) -> Any:
    """An HDF5 attribute as a JSON-ready value: JSON strings parsed, numpy values as Python ones."""
    if isinstance(value, bytes):
        value = value.decode(errors="replace")
    if isinstance(value, str) and value[:1] in ("{", "["):
        try:
            return json.loads(value)
        except json.JSONDecodeError:
            return value
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    return value


def _is_locked(exc: OSError) -> bool:
    return getattr(exc, "errno", None) == 11 or "lock" in str(exc).lower()


@dataclass
class RunInfo:
    """One stored run as listed.

    Attributes:
        run_id: the run's id (its file name without ``.h5``).
        path: the file.
        status: one of :data:`LISTED_STATUSES`.
        start_time, end_time: ISO 8601 UTC strings ('' when unknown).
        fault_reason: why it faulted ('' if it did not).
        metrics: the stored step metrics (empty when not stored).
        samples: number of ticks stored (None while locked).
        duration_s: time span of the stored ticks, s (None while locked).
        size_bytes: file size, bytes.
        error: why the file could not be read ('' if it could).
    """

    run_id: str
    path: Path
    status: str
    start_time: str = ""
    end_time: str = ""
    fault_reason: str = ""
    metrics: dict[str, Any] = field(default_factory=dict)
    samples: int | None = None
    duration_s: float | None = None
    size_bytes: int = 0
    backend: str = ""
    error: str = ""

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready view (``path`` as a string)."""
        return {
            "run_id": self.run_id,
            "file": str(self.path),
            "status": self.status,
            "start_time": self.start_time,
            "end_time": self.end_time,
            "fault_reason": self.fault_reason,
            "metrics": self.metrics,
            "samples": self.samples,
            "duration_s": self.duration_s,
            "size_bytes": self.size_bytes,
            "backend": self.backend,
            "error": self.error,
        }


def run_info(path: str | Path) -> RunInfo:
    """What the listing says about one run file (never raises on a bad or locked file)."""
    p = Path(path)
    info = RunInfo(run_id=p.stem, path=p, status="unreadable")
    try:
        info.size_bytes = p.stat().st_size
    except OSError as exc:
        info.error = str(exc)
        return info
    if p.resolve() in writing_paths():
        info.status = "running"
        return info
    try:
        with h5py.File(p, "r") as h5:
            attrs = {k: decode_attr(v) for k, v in h5.attrs.items()}
            if "time" in h5:
                t = h5["time"]
                info.samples = int(t.shape[0])
                if t.shape[0] > 0:
                    info.duration_s = float(t[-1] - t[0])
    except OSError as exc:
        if _is_locked(exc):
            info.status = "running"
        else:
            info.error = f"{type(exc).__name__}: {exc}"
        return info
    except Exception as exc:  # a damaged file must not break the listing
        info.error = f"{type(exc).__name__}: {exc}"
        return info
    status = str(attrs.get("status", ""))
    info.status = "interrupted" if status == "running" else (status or "unreadable")
    info.run_id = str(attrs.get("run_id", p.stem)) or p.stem
    info.start_time = str(attrs.get("start_time", ""))
    info.end_time = str(attrs.get("end_time", ""))
    info.fault_reason = str(attrs.get("fault_reason", ""))
    info.backend = str(attrs.get("backend", ""))
    metrics = attrs.get("metrics", {})
    info.metrics = metrics if isinstance(metrics, dict) else {}
    return info


def list_runs(runs_dir: str | Path = DEFAULT_RUNS_DIR) -> list[RunInfo]:
    """Every run file in ``runs_dir``, newest first (an absent directory lists nothing)."""
    d = Path(runs_dir)
    if not d.is_dir():
        return []
    files = sorted(d.glob("*.h5"), key=lambda f: f.name, reverse=True)
    return [run_info(f) for f in files]


def run_path(runs_dir: str | Path, run_id: str, allow_path: bool = False) -> Path:
    """The file of run ``run_id`` in ``runs_dir`` (an id or a unique id prefix). Raises RigInputError.

    ``allow_path`` (the command line) also accepts a path to a ``.h5`` file anywhere;
    the server never sets it, so a request can only name runs inside its runs directory.
    """
    direct = Path(run_id)
    if allow_path and direct.suffix == ".h5" and direct.is_file():
        return direct
    d = Path(runs_dir)
    if "/" in run_id or "\\" in run_id or run_id.startswith("."):
        raise RigInputError(f"run id {run_id!r} is not valid: give an id as listed by `rig runs ls`")
    exact = d / f"{run_id}.h5"
    if exact.is_file():
        return exact
    matches = sorted(d.glob(f"{run_id}*.h5")) if d.is_dir() else []
    if len(matches) == 1:
        return matches[0]
    if not matches:
        raise RigInputError(f"no run {run_id!r} in {d}/ (list them with `rig runs ls --runs {d}`)")
    raise RigInputError(f"run id {run_id!r} is ambiguous in {d}/: {', '.join(m.stem for m in matches[:5])}")


@dataclass
class RunData:
    """A stored run read into memory: root attributes (decoded) and per-tick datasets."""

    path: Path
    attrs: dict[str, Any]
    data: dict[str, np.ndarray]
    link: dict[str, int]

    @property
    def run_id(self) -> str:
        """The run's id."""
        return str(self.attrs.get("run_id", self.path.stem))


def open_run(path: str | Path) -> RunData:
    """Read a run file. Raises RigInputError while it is being written (locked) or if unreadable."""
    p = Path(path)
    if p.resolve() in writing_paths():
        raise RigInputError(f"run {p.stem} is still being written; try again when it has ended")
    try:
        with h5py.File(p, "r") as h5:
            attrs = {k: decode_attr(v) for k, v in h5.attrs.items()}
            data = {name: ds[()] for name, ds in h5.items() if isinstance(ds, h5py.Dataset)}
            link = {k: int(v) for k, v in h5["link"].attrs.items()} if "link" in h5 else {}
    except OSError as exc:
        if _is_locked(exc):
            raise RigInputError(f"run {p.stem} is still being written; try again when it has ended") from None
        raise RigInputError(f"run file {p} cannot be read: {exc}") from None
    if not link and isinstance(attrs.get("link"), dict):
        link = {k: int(v) for k, v in attrs["link"].items()}
    return RunData(path=p, attrs=attrs, data=data, link=link)


def run_metrics(run: RunData) -> dict[str, Any]:
    """The run's step metrics: the stored ones, or computed from its data (e.g. an interrupted run)."""
    stored = run.attrs.get("metrics")
    if isinstance(stored, dict) and stored:
        return stored
    from rig.metrics import step_metrics

    d = run.data
    if "time" not in d or len(d["time"]) < 2:
        return {}
    reference = d["reference"][:, 0] if "reference" in d else np.zeros(len(d["time"]))
    ref_final = float(reference[-1])
    return step_metrics(
        d["time"],
        d["position"],
        ref_final,
        d["voltage"],
        saturated=d.get("saturated"),
        smc_term=d.get("smc"),
    )


#: CSV columns: (header with unit, dataset, column index or None).
_CSV_COLUMNS: tuple[tuple[str, str, int | None], ...] = (
    ("time_s", "time", None),
    ("seq", "seq", None),
    ("counts_active", "counts", 0),
    ("counts_passive", "counts", 1),
    ("x_ac_m", "position", 0),
    ("x_pc_m", "position", 1),
    ("x_ac_est_m", "state", 0),
    ("x_pc_est_m", "state", 1),
    ("v_ac_est_m_s", "state", 2),
    ("v_pc_est_m_s", "state", 3),
    ("reference_ac_m", "reference", 0),
    ("reference_pc_m", "reference", 1),
    ("voltage_v", "voltage", None),
    ("voltage_applied_v", "voltage_applied", None),
    ("voltage_cmd_v", "voltage_cmd", None),
    ("feedback_v", "feedback", None),
    ("smc_v", "smc", None),
    ("sliding", "sliding", None),
    ("saturated", "saturated", None),
    ("lateness_s", "lateness", None),
    ("compute_time_s", "compute_time", None),
)


def export_csv(run: RunData, csv_path: str | Path) -> int:
    """Write the run's per-tick data as CSV (one row per tick, units in the headers); returns the row count."""
    columns = [(h, run.data[n], i) for h, n, i in _CSV_COLUMNS if n in run.data]
    if not columns:
        raise RigInputError(f"run {run.run_id} has no per-tick data to export")
    n_rows = min(len(arr) for _, arr, _ in columns)
    out = Path(csv_path)
    try:
        fh = out.open("w", newline="")
    except OSError as exc:
        raise RigInputError(f"cannot write CSV file {out}: {exc.strerror}") from None
    with fh:
        writer = csv.writer(fh)
        writer.writerow([h for h, _, _ in columns])
        cols = [arr[:n_rows] if i is None else arr[:n_rows, i] for _, arr, i in columns]
        for row in zip(*cols, strict=True):
            writer.writerow([_csv_cell(v) for v in row])
    return n_rows


def _csv_cell(value: Any) -> str:
    if isinstance(value, float | np.floating):
        v = float(value)
        return repr(v) if math.isfinite(v) else str(v)
    return str(int(value)) if isinstance(value, np.integer) else str(value)


def summary(run: RunData) -> dict[str, Any]:
    """A JSON-ready summary of a stored run for `rig runs show`: attributes, metrics, link, sizes."""
    info = run_info(run.path)
    attrs: Mapping[str, Any] = run.attrs
    return {
        "run_id": run.run_id,
        "file": str(run.path),
        "status": info.status,
        "fault_reason": attrs.get("fault_reason", ""),
        "start_time": attrs.get("start_time", ""),
        "end_time": attrs.get("end_time", ""),
        "samples": info.samples,
        "duration_s": info.duration_s,
        "metrics": run_metrics(run),
        "link": run.link,
        "attrs": {k: v for k, v in attrs.items() if k not in ("metrics", "link")},
    }

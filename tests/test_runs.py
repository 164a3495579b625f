"""rig.runs and `rig runs`: list, show, metrics and CSV export of stored runs."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest

from rig.cli import main
from rig.errors import RigInputError
from rig.runs import export_csv, list_runs, open_run, run_metrics, run_path
from rig.runtime.recorder import RunRecorder
from rig.runtime.ring import TickRing


def _step_run(runs: Path, run_id: str, status: str = "completed") -> Path:
    """A stored run of a first-order step to 0.1 m (both carts)."""
    ring = TickRing()
    rec = RunRecorder(runs, {"backend": "sim", "controller": "state-feedback"}, run_id=run_id)
    t = np.arange(0, 4.0, 1e-3)
    x = 0.1 * (1 - np.exp(-t / 0.3))
    for k in range(len(t)):
        c = round(x[k] / 22.7485e-6)
        ring.push(
            (
                t[k],
                k,
                (c, c),
                (x[k], x[k]),
                (x[k], x[k], 0.0, 0.0),
                (0.1, 0.1),
                1.0,
                1.0,
                1.0,
                1.0,
                0.0,
                0.0,
                0,
                1,
                0,
                1e-6,
                3e-6,
            )
        )
    rec.append_rows(ring.read_since(0)[0])
    return rec.close(status, fault_reason="speed limit: test" if status == "faulted" else None, link={"seq_gaps": 2})


def test_list_newest_first_with_statuses(tmp_path: Path) -> None:
    _step_run(tmp_path, "20260101T000000-000-aaaa")
    _step_run(tmp_path, "20260102T000000-000-bbbb", "faulted")
    runs = list_runs(tmp_path)
    assert [r.run_id for r in runs] == ["20260102T000000-000-bbbb", "20260101T000000-000-aaaa"]
    assert [r.status for r in runs] == ["faulted", "completed"]
    assert runs[0].fault_reason == "speed limit: test"
    assert runs[1].samples == 4000 and runs[1].duration_s == pytest.approx(3.999)
    assert list_runs(tmp_path / "absent") == []


def test_metrics_are_computed_when_not_stored(tmp_path: Path) -> None:
    run = open_run(_step_run(tmp_path, "20260101T000000-000-aaaa"))
    m = run_metrics(run)
    assert abs(m["active"]["final_error_m"]) < 1e-4
    assert m["active"]["overshoot_pct"] == pytest.approx(0.0, abs=1e-6)


def test_csv_export_has_units_in_headers_and_every_tick(tmp_path: Path) -> None:
    run = open_run(_step_run(tmp_path, "20260101T000000-000-aaaa"))
    n = export_csv(run, tmp_path / "run.csv")
    assert n == 4000
    with (tmp_path / "run.csv").open() as fh:
        rows = list(csv.reader(fh))
    header = rows[0]
    for col in ("time_s", "x_ac_m", "x_pc_m", "voltage_v", "lateness_s", "compute_time_s", "v_ac_est_m_s"):
        assert col in header
    assert len(rows) == 4001
    last = dict(zip(header, rows[-1], strict=True))
    assert float(last["time_s"]) == pytest.approx(3.999)
    assert float(last["x_ac_m"]) == pytest.approx(0.1 * (1 - np.exp(-3.999 / 0.3)))


def test_run_path_by_id_prefix_and_errors(tmp_path: Path) -> None:
    a = _step_run(tmp_path, "20260101T000000-000-aaaa")
    _step_run(tmp_path, "20260101T000000-000-abbb")
    assert run_path(tmp_path, "20260101T000000-000-aaaa") == a
    assert run_path(tmp_path, "20260101T000000-000-aa") == a
    with pytest.raises(RigInputError, match="ambiguous"):
        run_path(tmp_path, "20260101")
    with pytest.raises(RigInputError, match="no run"):
        run_path(tmp_path, "nope")
    with pytest.raises(RigInputError, match="not valid"):
        run_path(tmp_path, "../etc")


def test_cli_ls_show_export(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    _step_run(tmp_path, "20260101T000000-000-aaaa", "stopped")
    assert main(["runs", "ls", "--runs", str(tmp_path), "--json"]) == 0
    listed = json.loads(capsys.readouterr().out)
    assert listed[0]["run_id"] == "20260101T000000-000-aaaa" and listed[0]["status"] == "stopped"
    assert main(["runs", "ls", "--runs", str(tmp_path)]) == 0
    assert "stopped" in capsys.readouterr().out
    assert main(["runs", "show", "20260101T000000-000-aaaa", "--runs", str(tmp_path), "--json"]) == 0
    shown = json.loads(capsys.readouterr().out)
    assert shown["status"] == "stopped" and shown["link"] == {"seq_gaps": 2} and shown["samples"] == 4000
    csv_file = tmp_path / "out.csv"
    assert main(["runs", "export", "20260101T000000-000-aaaa", "--csv", str(csv_file), "--runs", str(tmp_path)]) == 0
    assert csv_file.read_text().startswith("time_s,")
    assert "wrote 4000 rows" in capsys.readouterr().err
    assert main(["runs", "show", "missing", "--runs", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "no run 'missing'" in err and err.count("\n") == 1


def test_a_path_is_accepted_only_when_allowed(tmp_path: Path) -> None:
    other = tmp_path / "elsewhere"
    path = _step_run(other, "20260101T000000-000-cccc")
    with pytest.raises(RigInputError):
        run_path(tmp_path, str(path))
    assert run_path(tmp_path, str(path), allow_path=True) == path

"""Maneuvers and the tick ring."""

from __future__ import annotations

import numpy as np
import pytest

from rig.errors import RigInputError
from rig.runtime.maneuver import Maneuver, parse_sequence
from rig.runtime.ring import TICK_DTYPE, TickRing


def test_step_holds_its_reference() -> None:
    m = Maneuver.step()
    assert m.reference_at(0.0) == 0.1
    assert m.reference_at(7.9) == 0.1
    assert m.duration_s == 8.0


def test_sequence_switches_at_the_dwell_boundaries() -> None:
    m = Maneuver.sequence([(0.1, 2.0), (-0.05, 1.5), (0.0, 1.0)])
    assert m.duration_s == pytest.approx(4.5)
    assert [m.reference_at(t) for t in (0.0, 1.999, 2.0, 3.49, 3.5, 10.0)] == [0.1, 0.1, -0.05, -0.05, 0.0, 0.0]
    assert m.to_dict()["segments"] == [[0.0, 0.1], [2.0, -0.05], [3.5, 0.0]]


def test_return_to_zero() -> None:
    m = Maneuver.return_to_zero(3.0)
    assert m.reference_at(1.0) == 0.0 and m.kind == "return_to_zero"


@pytest.mark.parametrize(
    "build",
    [
        lambda: Maneuver.step(0.31),
        lambda: Maneuver.step(-0.4),
        lambda: Maneuver.sequence([(0.1, 1.0), (0.35, 1.0)]),
        lambda: Maneuver.step(0.2, travel_limit_m=0.15),
    ],
)
def test_a_reference_beyond_the_travel_limit_is_refused(build) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(RigInputError, match="beyond the travel limit"):
        build()


def test_bad_durations_and_limits_are_refused() -> None:
    with pytest.raises(RigInputError, match="duration"):
        Maneuver.step(0.1, 0.0)
    with pytest.raises(RigInputError, match="dwell"):
        Maneuver.sequence([(0.1, -1.0)])
    with pytest.raises(RigInputError, match="travel limit"):
        Maneuver.step(0.1, travel_limit_m=0.5)
    assert Maneuver.step(0.39, travel_limit_m=0.4).reference_at(0.0) == 0.39


def test_parse_sequence() -> None:
    assert parse_sequence("0.1:4, 0:2.5") == [(0.1, 4.0), (0.0, 2.5)]
    with pytest.raises(RigInputError, match="REF:DWELL"):
        parse_sequence("0.1-4")


def _row(k: int) -> tuple:  # type: ignore[type-arg]
    return (k * 1e-3, k, (k, -k), (0.0, 0.0), np.zeros(4), (0.1, 0.1), 1.0, 1.0, 1.0, 1.0, 0.0, 0.0, 0, 1, 0, 0.0, 0.0)


def test_ring_readers_get_every_row_in_order() -> None:
    ring = TickRing(capacity=64)
    cursor = ring.written
    got: list[int] = []
    for k in range(200):
        ring.push(_row(k))
        if k % 10 == 9:
            rows, cursor, lost = ring.read_since(cursor)
            assert lost == 0
            got.extend(rows["seq"].tolist())
    assert got == list(range(200))
    assert rows.dtype == TICK_DTYPE
    assert rows["counts"][-1].tolist() == [199, -199]


def test_a_slow_reader_loses_the_oldest_rows_and_is_told_how_many() -> None:
    ring = TickRing(capacity=50)
    for k in range(120):
        ring.push(_row(k))
    rows, cursor, lost = ring.read_since(0)
    assert lost == 70
    assert rows["seq"].tolist() == list(range(70, 120))
    assert cursor == 120
    assert ring.last(3)["seq"].tolist() == [117, 118, 119]

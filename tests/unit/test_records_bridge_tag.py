"""The ``--vision oracle`` stand-in names itself in every record the bridge writes."""

from __future__ import annotations

from controller.cell.events import EventKind
from controller.ipc.records import EventRecord
from controller.ops.records import DefectRecord, ObjectRecord, Record
from controller.ops.records import EventRecord as RowEvent
from controller.ops.records_bridge import RecordsBridge


def feed(tag: str) -> list[Record]:
    rows: list[Record] = []
    bridge = RecordsBridge(lambda r: rows.append(r) or True, wall=lambda: 1.0, tag=tag)
    bridge.feed(
        (
            EventRecord(EventKind.TRIGGERED, 0.0, 0.0, 1, data=(("recipe", "potato"),)),
            EventRecord(EventKind.DEFECT_TREATED, 1.0, 0.0, 1, 0, data=(("defect_class", "a"),)),
            EventRecord(EventKind.FAULT, 1.5, 0.0, 0, text="estop"),
            EventRecord(EventKind.LEFT_WINDOW, 2.0, 0.0, 1, data=(("status", "ok"),)),
        )
    )
    return rows


def test_every_record_of_the_oracle_says_so() -> None:
    rows = feed("oracle")
    objects = [r for r in rows if isinstance(r, ObjectRecord)]
    assert len(objects) == 2 and all("oracle" in r.flags for r in objects)
    defects = [r for r in rows if isinstance(r, DefectRecord)]
    assert defects and all(r.detail.startswith("(oracle)") for r in defects)
    # The reason stays a code: the treated defect has none.
    assert all(r.reason == "" for r in defects)
    assert [r.text for r in rows if isinstance(r, RowEvent)] == ["(oracle) estop"]


def test_the_pipeline_s_records_are_untouched() -> None:
    rows = feed("")
    assert all("oracle" not in r.flags for r in rows if isinstance(r, ObjectRecord))
    assert [r.text for r in rows if isinstance(r, RowEvent)] == ["estop"]


def test_a_quality_context_event_keeps_its_value_as_text() -> None:
    """The lot an operator set is not the oracle's: its event's text is the value,
    which a restart reads back."""
    rows: list[Record] = []
    bridge = RecordsBridge(lambda r: rows.append(r) or True, wall=lambda: 1.0, tag="oracle")
    bridge.set_context("lot", "L7")
    assert [(r.kind, r.text) for r in rows if isinstance(r, RowEvent)] == [("lot_set", "L7")]

"""One schema per answer (docs/design.md sections 13 and 34).

Every answer is declared once, as a TypedDict in `epg.tasks.schema`, for the CLI's `--json`, the
Python call and the HTTP API. Three answers are a task's record (a dataclass with methods)
written out whole with `asdict`; the record and the answer are then two declarations of one
set of keys, kept because the schema cannot import the record (tasks.live and tasks.loops import
the schema: a circle; mapping.correct would load the mapping stack at every CLI start). These
tests fail when the two drift apart: the same keys, in the same order, with the same types.
"""

from __future__ import annotations

import dataclasses

import pytest
from typing_extensions import get_type_hints

from epg.mapping.correct import CorrectionReport
from epg.tasks.live import FrameAck
from epg.tasks.loops import LoopCandidate
from epg.tasks.schema import Correction, FrameAckAnswer, LoopEntry, VerdictFields
from epg.tasks.verdict import Verdict

RECORD_ANSWERS = [(FrameAck, FrameAckAnswer), (CorrectionReport, Correction), (LoopCandidate, LoopEntry)]


class TestRecordsAndTheirAnswers:
    @pytest.mark.parametrize(("record", "answer"), RECORD_ANSWERS, ids=lambda t: t.__name__)
    def test_a_record_and_its_answer_declare_the_same_keys_and_types(self, record: type,
                                                                     answer: type) -> None:
        fields = get_type_hints(record)
        keys = get_type_hints(answer)
        assert list(fields) == [f.name for f in dataclasses.fields(record)] == list(keys), \
            f"{record.__name__} and {answer.__name__} declare different keys (or orders)"
        differ = {k: (fields[k], keys[k]) for k in fields if fields[k] != keys[k]}
        assert not differ, f"{record.__name__} and {answer.__name__} declare different types: {differ}"

    def test_the_verdict_writes_only_declared_keys_in_their_order(self) -> None:
        declared = list(get_type_hints(VerdictFields))
        for verdict in (Verdict(None, 0.2, None, "simple", reason="too few nodes"),
                        Verdict(True, 0.9, 0.5, "bundle", rule="support 0.9 >= 0.5")):
            written = list(verdict.to_json())
            assert written == [k for k in declared if k in written]
            assert set(declared) - set(written) <= {"verdict_reason"}

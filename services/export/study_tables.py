"""The study data package's own tables and every table's column types (pure: no I/O).

:data:`STUDY_COLUMNS` describes the study tables (participants, visits, assignments, consents,
answers, participant_flow) as :data:`services.export.tables.COLUMNS` does the session tables;
:data:`FIELD_TYPES` gives the Table Schema type of every column of both, and
:func:`field_type` falls back on the values for a column this module does not know yet (one
added to tables.py later). The row builders take the storage models (duck-typed).
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Mapping, Sequence
from datetime import datetime
from typing import Any

from storage.models import VISIT_ACTIVE

#: The sessions table of a study package: today's columns and the visit it belongs to.
SESSION_VISIT_COLUMNS = {
    "visit_id": "visit the session belongs to (visits.visit_id), empty if none",
    "visit_step": "step_index of the visit's run step it ran, empty if none",
}

STUDY_COLUMNS: dict[str, dict[str, str]] = {
    "participants": {
        "participant_code": "pseudonymous participant code (no names are recorded)",
        "participant_kind": "real (a person) or simulated (lunaa simulate)",
        "created_at": "ISO 8601 UTC time the participant was registered",
    },
    "visits": {
        "visit_id": "visit number (unique in the database)",
        "participant_code": "the participant's code, empty once the participant was deleted "
                            "(withdrawal with deletion: the visit's shell stays for the flow)",
        "condition": "between-subject condition assigned at enrolment",
        "slot": "position in the permuted-block list (rule block_list), empty otherwise",
        "station": "station (booth) of the visit, empty for a lab without stations",
        "status": "enrolled / in_progress / completed / refused / abandoned / withdrawn",
        "step_index": "current (or last) step, 0-based into the visit's steps",
        "n_steps": "number of steps of the visit",
        "steps_json": "the visit's resolved steps (run order, protocol, variant) as JSON",
        "study_version": "version of the study file at enrolment",
        "study_sha256": "SHA-256 of the study file text at enrolment",
        "enrolled_at": "ISO 8601 UTC time of enrolment (assignment)",
        "consented_at": "ISO 8601 UTC time consent was given, empty if not",
        "ended_at": "ISO 8601 UTC time the visit ended, empty if not",
    },
    "assignments": {
        "assignment_id": "audit row number",
        "at": "ISO 8601 UTC time of the assignment event",
        "visit_id": "visit it concerns (kept after a deletion)",
        "event": "assigned / reassigned / freed",
        "rule": "assignment rule: balanced (by completion) or block_list",
        "result": "condition assigned, or whose slot was freed",
        "slot": "block-list slot, empty for the balanced rule",
        "reason": "why: what the rule decided on, or abandoned / withdrawn / consent refused",
        "actor": "who: api <address>, cli <user> or tablet",
        "counts_json": "what the rule saw per condition ({completed, active, counted}) as JSON",
    },
    "consents": {
        "consent_id": "consent row number",
        "visit_id": "visit the consent was given in",
        "participant_code": "the participant's code",
        "consent_version": "version of the consent text shown",
        "text_sha256": "SHA-256 of the consent text shown",
        "given_at": "ISO 8601 UTC time consent was given",
    },
    "answers": {
        "visit_id": "visit of the answer",
        "participant_code": "the participant's code",
        "step_index": "the questionnaire step within the visit (0-based)",
        "questionnaire": "questionnaire id (the study file's)",
        "item": "item id within the questionnaire",
        "value_json": "the answer as JSON: a string (single choice, text), a list of strings "
                      "(multiple choice), an integer (Likert point) or a number",
        "answered_at": "ISO 8601 UTC time the questionnaire step was submitted",
    },
    "participant_flow": {
        "condition": "condition, or 'all' for the study as a whole",
        "assigned": "visits assigned (enrolled) to the condition",
        "consented": "of those, visits whose participant gave consent",
        "completed": "visits that reached the end step",
        "in_progress": "visits still under way (enrolled or in progress)",
        "refused": "visits that ended by consent refused",
        "abandoned": "visits the experimenter ended (data kept)",
        "withdrawn": "visits the participant withdrew from",
    },
}

_S, _I, _N, _B, _T = "string", "integer", "number", "boolean", "datetime"
FIELD_TYPES: dict[str, dict[str, str]] = {
    "sessions": {"session_id": _S, "participant_code": _S, "participant_kind": _S,
                 "protocol": _S, "variant": _S, "seed": _I, "status": _S, "started_at": _T,
                 "ended_at": _T, "n_events": _I, "visit_id": _I, "visit_step": _I},
    "events": {"session_id": _S, "seq": _I, "mono_ns": _I, "wall_ms": _N, "topic": _S,
               "payload_json": _S},
    "decisions": {"session_id": _S, "seq": _I, "episode": _I, "step": _I, "state_id": _I,
                  "state_name": _S, "action": _I, "action_name": _S, "source": _S,
                  "advised_action": _I, "rejected": _B, "t_h": _N, "t_q": _N, "beta": _N,
                  "p_reject": _N, "b_i": _N, "b_i_source": _S, "advice_timed_out": _B,
                  "request_id": _S},
    "advice": {"session_id": _S, "seq": _I, "request_id": _S, "state_name": _S, "action": _I,
               "action_name": _S, "response_time_ms": _N, "wall_ms": _N},
    "episodes": {"session_id": _S, "seq": _I, "episode": _I, "return": _N, "steps": _I,
                 "success": _B, "feedback_shown": _B, "object_id": _S, "run": _I},
    "replay_results": {"session_id": _S, "variant": _S, "seed": _I, "params_key": _S,
                       "mean_return": _N, "n_episodes": _I, "params_json": _S,
                       "created_at": _T},
    "replay_curves": {"session_id": _S, "variant": _S, "seed": _I, "params_key": _S,
                      "episode": _I, "return": _N},
    "participants": {"participant_code": _S, "participant_kind": _S, "created_at": _T},
    "visits": {"visit_id": _I, "participant_code": _S, "condition": _S, "slot": _I,
               "station": _S, "status": _S, "step_index": _I, "n_steps": _I,
               "steps_json": _S, "study_version": _S, "study_sha256": _S, "enrolled_at": _T,
               "consented_at": _T, "ended_at": _T},
    "assignments": {"assignment_id": _I, "at": _T, "visit_id": _I, "event": _S, "rule": _S,
                    "result": _S, "slot": _I, "reason": _S, "actor": _S, "counts_json": _S},
    "consents": {"consent_id": _I, "visit_id": _I, "participant_code": _S,
                 "consent_version": _S, "text_sha256": _S, "given_at": _T},
    "answers": {"visit_id": _I, "participant_code": _S, "step_index": _I,
                "questionnaire": _S, "item": _S, "value_json": _S, "answered_at": _T},
    "participant_flow": {"condition": _S, **{k: _I for k in (
        "assigned", "consented", "completed", "in_progress", "refused", "abandoned",
        "withdrawn")}},
}


#: Per-event tables whose extra columns are fields of a message (their type comes from it).
_MESSAGES = {"decisions": "Action", "advice": "Advice", "episodes": "Episode"}


def message_type(table: str, column: str) -> str | None:
    """The Table Schema type of ``column`` from the message model the table's rows come from
    (a timing field of ``Advice``, say); None if it is not one of its fields."""
    import types
    import typing

    from services.common import messages

    name = _MESSAGES.get(table)
    model = getattr(messages, name) if name else None
    fields = model.model_fields if model is not None else {}
    info = fields.get(column) or next(
        (f for f in fields.values() if f.alias == column), None)
    if info is None:
        return None
    ann: Any = info.annotation
    while True:
        origin = typing.get_origin(ann)
        if origin is typing.Annotated:
            ann = typing.get_args(ann)[0]
        elif origin in (typing.Union, types.UnionType):
            args = [a for a in typing.get_args(ann) if a is not type(None)]
            if len(args) != 1:
                return None
            ann = args[0]
        elif origin is typing.Literal:
            vals = typing.get_args(ann)
            return _S if all(isinstance(v, str) for v in vals) else None
        else:
            break
    return {bool: _B, int: _I, float: _N, str: _S}.get(ann)


def field_type(table: str, column: str, values: Iterable[Any]) -> str:
    """The column's Table Schema type: declared, else its message field's, else what every
    non-empty value is."""
    known = FIELD_TYPES.get(table, {}).get(column) or message_type(table, column)
    if known is not None:
        return known
    seen = [v for v in values if v is not None and v != ""]
    if not seen:
        return "any"
    if all(isinstance(v, bool) for v in seen):
        return _B
    if all(isinstance(v, int) and not isinstance(v, bool) for v in seen):
        return _I
    if all(isinstance(v, int | float) and not isinstance(v, bool) for v in seen):
        return _N
    return _S


def iso(value: datetime | None) -> str | None:
    """A UTC datetime as Table Schema's ISO 8601 (``2026-12-22T14:00:00.123456Z``)."""
    return None if value is None else value.strftime("%Y-%m-%dT%H:%M:%S.%fZ")


def participant_rows(participants: Iterable[Any]) -> list[dict[str, Any]]:
    return [{"participant_code": p.code, "participant_kind": p.kind,
             "created_at": iso(p.created_at)} for p in participants]


def visit_rows(visits: Iterable[Any], codes: Mapping[int, str]) -> list[dict[str, Any]]:
    return [{"visit_id": v.id, "participant_code": codes.get(v.participant_id),
             "condition": v.condition, "slot": v.slot, "station": v.station,
             "status": v.status, "step_index": v.step_index, "n_steps": len(v.steps or []),
             "steps_json": json.dumps(v.steps, sort_keys=True), "study_version": v.study_version,
             "study_sha256": v.study_sha256, "enrolled_at": iso(v.enrolled_at),
             "consented_at": iso(v.consented_at), "ended_at": iso(v.ended_at)}
            for v in visits]


def assignment_rows(rows: Iterable[Any]) -> list[dict[str, Any]]:
    return [{"assignment_id": a.id, "at": iso(a.at), "visit_id": a.visit_id, "event": a.event,
             "rule": a.rule, "result": a.result, "slot": a.slot, "reason": a.reason,
             "actor": a.actor, "counts_json": json.dumps(a.counts, sort_keys=True)}
            for a in rows]


def consent_rows(rows: Iterable[Any], codes: Mapping[int, str]) -> list[dict[str, Any]]:
    return [{"consent_id": c.id, "visit_id": c.visit_id,
             "participant_code": codes.get(c.participant_id),
             "consent_version": c.consent_version, "text_sha256": c.text_sha256,
             "given_at": iso(c.given_at)} for c in rows]


def answer_rows(rows: Iterable[Any], codes: Mapping[int, str]) -> list[dict[str, Any]]:
    return [{"visit_id": a.visit_id, "participant_code": codes.get(a.participant_id),
             "step_index": a.step_index, "questionnaire": a.questionnaire, "item": a.item,
             "value_json": json.dumps(a.value), "answered_at": iso(a.answered_at)}
            for a in rows]


def flow_rows(visits: Iterable[Any], conditions: Sequence[str]) -> list[dict[str, Any]]:
    """The participant flow (CONSORT-style): per condition (the study's, then any other a
    visit has) and for ``all``: assigned, consented, completed, in progress, refused,
    abandoned, withdrawn. A withdrawn visit whose participant was deleted still counts."""
    names = list(dict.fromkeys([*conditions, *(v.condition for v in visits)]))
    empty = {k: 0 for k in STUDY_COLUMNS["participant_flow"] if k != "condition"}
    per = {c: dict(empty) for c in [*names, "all"]}
    for v in visits:
        for key in (v.condition, "all"):
            row = per[key]
            row["assigned"] += 1
            row["consented"] += v.consented_at is not None
            if v.status in VISIT_ACTIVE:
                row["in_progress"] += 1
            elif v.status in row:
                row[v.status] += 1
    return [{"condition": c, **counts} for c, counts in per.items()]

"""Experimenter REST: pseudonymous participants."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Path, Request, status

from services.common.messages import INT64_MAX
from services.study_server.deps import DbDep, Experimenter
from services.study_server.errors import ApiError, ApiErrorCode
from services.study_server.schemas import ParticipantCreate, ParticipantPublic
from storage import repo, withdrawal

router = APIRouter(prefix="/api/participants", tags=["participants"], dependencies=[Experimenter])


@router.post("", status_code=status.HTTP_201_CREATED, response_model=ParticipantPublic)
def create_participant(body: ParticipantCreate, db: DbDep) -> ParticipantPublic:
    try:
        p = repo.create_participant(db, code=body.code, study_id=body.study_id,
                                   kind=body.kind)
    except ValueError as err:
        raise ApiError(status.HTTP_409_CONFLICT, str(err), ApiErrorCode.DUPLICATE) from None
    return ParticipantPublic.model_validate(p)


@router.get("", response_model=list[ParticipantPublic])
def list_participants(db: DbDep) -> list[ParticipantPublic]:
    return [ParticipantPublic.model_validate(p) for p in repo.list_participants(db)]


@router.delete("/{participant_id}")
def delete_participant(participant_id: Annotated[int, Path(ge=1, le=INT64_MAX)], db: DbDep,
                       request: Request) -> dict[str, Any]:
    """Withdrawal: every session, event (camera frames and face data too) and replay result
    of the participant goes; an audit row keeps when, by whom and how much, no data."""
    who = f"api {request.client.host if request.client else 'unknown'}"
    try:
        counts = withdrawal.delete_participant(db, participant_id=participant_id, actor=who)
    except withdrawal.ParticipantBusy as err:
        raise ApiError(status.HTTP_409_CONFLICT, str(err), ApiErrorCode.STATUS_CONFLICT) from None
    if counts is None:
        raise ApiError(status.HTTP_404_NOT_FOUND, f"no participant {participant_id}")
    return {"deleted": counts}

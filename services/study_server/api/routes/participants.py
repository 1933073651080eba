"""Experimenter REST: pseudonymous participants."""

from __future__ import annotations

from fastapi import APIRouter, status

from services.study_server.deps import DbDep, Experimenter
from services.study_server.errors import ApiError, ApiErrorCode
from services.study_server.schemas import ParticipantCreate, ParticipantPublic
from storage import repo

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

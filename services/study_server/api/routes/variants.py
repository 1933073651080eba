"""Experimenter REST: the learner variants a session can use (the new-session form's choices)."""

from __future__ import annotations

from fastapi import APIRouter

from services.study_server.deps import Experimenter

router = APIRouter(prefix="/api/variants", tags=["variants"], dependencies=[Experimenter])


@router.get("", response_model=list[str])
def list_variants() -> list[str]:
    """Every variant name the learner knows, in the order the paper introduces them."""
    from services.learner.config import all_variants

    return all_variants()

"""What every page is told before it runs: ``/pages/rules.js``, an ES module the pages import
(``import { RULES } from "/pages/rules.js"``), made from the server's own constants, so no page
writes a rule of the server again: the tablet seat's id pattern, the join codes' pattern and
the WebSocket close codes after which a page does not connect again. A session's statuses
come in its frames (the tablet's ``hello``, the dashboard's session frame, ``SessionPublic``).
"""

from __future__ import annotations

import json
from typing import Any

from fastapi import APIRouter
from fastapi.responses import Response

from services.study_server.api.routes._ws import POLICY
from services.study_server.guards import CLOSE_MOVED, DEVICE
from services.study_server.schemas import JOIN_CODE_PATTERN

router = APIRouter(tags=["pages"])

#: Close codes after which a page stops: refused by policy once connected (the dashboard's
#: wrong token, an unknown session) and a tablet moved to another device. Any other close
#: (the server gone, CLOSE_IN_USE: another device holds the tablet, a slow client) is retried.
GIVE_UP_CLOSE_CODES = (POLICY, CLOSE_MOVED)

RULES: dict[str, Any] = {
    "device_pattern": DEVICE.pattern,
    "join_code_pattern": JOIN_CODE_PATTERN,
    "give_up_close_codes": list(GIVE_UP_CLOSE_CODES),
}
_MODULE = (f"// Made by the study server ({__name__}): its rules, for the pages.\n"
           f"export const RULES = Object.freeze({json.dumps(RULES, sort_keys=True)});\n")


@router.get("/pages/rules.js", include_in_schema=False)
def rules() -> Response:
    return Response(_MODULE, media_type="text/javascript",
                    headers={"Cache-Control": "no-cache"})

"""The learner variants' names (Sec. III-D and IV), a layer below the learner and the protocol
files: protocols, the study server and the learner check a name here, and the default variant
is written once.
"""

from __future__ import annotations

import re

VARIANTS = ("policy", "advice-module", "t-sc", "lunaa-c", "lunaa-r", "lunaa-b", "lunaa-cr",
            "lunaa-bc", "lunaa-br", "lunaa-bcr")
"""Every variant name, in the order the paper introduces them (a LUNAA variant's letters may
come in any order: ``lunaa-rc`` is ``lunaa-cr``)."""
DEFAULT_VARIANT = "lunaa-bcr"
"""The variant of a session when neither its start nor its protocol file names one
(:attr:`services.protocols.Protocol.default_variant`'s default). The study server writes the
session's variant in its row and names it in every start; the learner has no default of its
own, so the variant a session ran is the one recorded."""
LUNAA_VARIANT = re.compile(r"^lunaa-([bcr]{1,3})$")


def check_variant(name: str) -> str:
    """``name`` if it names a variant; ``ValueError`` naming the known ones otherwise."""
    m = LUNAA_VARIANT.match(name)
    if name in VARIANTS or (m and len(set(m.group(1))) == len(m.group(1))):
        return name
    raise ValueError(f"unknown variant {name!r}; known: {', '.join(VARIANTS)}")

"""The cue service: an advice's certainty from response time and facial dynamics (Eq. 4-7),
OpenFace input, calibration, the live session (session.py) and its Zenoh adapter (node.py)."""

"""Offline analyses of recorded sessions: behavioural cues (Sec. IV-B.2), OpenFace import."""

"""Routers, one module per URL resource: the pages (dashboard at /, tablet, visit), the
experimenter REST (participants, sessions, protocols, studies, stations, variants, plays,
system) and the WebSockets' shared plumbing (_ws.py)."""

"""Routers: participants, sessions, protocols, tablet, dashboard."""

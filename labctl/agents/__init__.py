"""Agents on the lab bus: access control for the supervisor and per-robot agents."""

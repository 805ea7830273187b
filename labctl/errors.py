"""The project's one root exception type and its user-facing children.

Every error labctl raises on purpose derives from :class:`LabctlError`, mixed with
the builtin it resembles (python-control's ``ControlDimension(ValueError)`` style),
so callers can catch either.
"""

from __future__ import annotations


class LabctlError(Exception):
    """Root of every error raised by labctl on purpose."""


class ProfileError(LabctlError, ValueError):
    """A profile is invalid; the message names the field, the value and what was expected."""


class ConfigurationError(LabctlError, ValueError):
    """A parameter passed to a core function is outside its valid range."""

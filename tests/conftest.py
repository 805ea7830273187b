"""Shared fixtures: the paper's profiles, loaded from the repository's profiles/ folder."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from labctl.profile import Profile, parse_profile

REPO = Path(__file__).resolve().parent.parent
PROFILES = REPO / "profiles"


def profile_dict(name: str) -> dict:
    return yaml.safe_load((PROFILES / f"{name}.yaml").read_text())


def load(name: str, **overrides) -> Profile:
    data = profile_dict(name)
    data.update(overrides)
    return parse_profile(data, name)


@pytest.fixture
def exp1_dict() -> dict:
    return profile_dict("paper-exp1-adrc")

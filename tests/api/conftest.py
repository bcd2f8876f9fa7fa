"""Shared fixtures of the voice API tests (helpers live in voice_kit.py)."""

from __future__ import annotations

import pytest
from voice_kit import make_pki


@pytest.fixture(scope="session")
def pki():
    """A test CA (root -> intermediate -> leaf key) and an untrusted rogue root."""
    return make_pki()

"""Shared fixtures: isolated buses, and a check that no virtual bus is left open."""

from __future__ import annotations

import random
import threading
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture
def udp_port() -> int:
    """A private udp_multicast port per test, so runs never hear each other."""
    return random.randrange(50000, 60000, 2)  # even: some tests use port + 1 too


@pytest.fixture(autouse=True)
def _no_leaked_threads():
    before = {t.ident for t in threading.enumerate()}
    yield
    leaked = [
        t
        for t in threading.enumerate()
        if t.ident not in before and t.is_alive() and t.name.startswith("abs-bench")
    ]
    assert not leaked, f"threads left running: {leaked}"

"""Fixtures of the client tests (helpers live in tests/support/clients.py)."""

from __future__ import annotations

import pytest

from tests.support.clients import FakeService, peers


@pytest.fixture
def linked():
    """(service-side session listening, client-side session connected, endpoint)."""
    with peers() as (a, b, ep):
        yield a, b, ep


@pytest.fixture
def fake_service(linked):
    """(FakeService on the listening session, client session, endpoint)."""
    a, b, ep = linked
    svc = FakeService(a)
    try:
        yield svc, b, ep
    finally:
        svc.close()

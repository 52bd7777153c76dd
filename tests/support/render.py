"""The headless renderer fixture of the tests that render (vision, objects)."""

from __future__ import annotations

from collections.abc import Iterator

import pytest

from vipose.service.vision.renderer import Renderer


@pytest.fixture(scope="module")
def renderer() -> Iterator[Renderer]:
    """One headless renderer per test module (a GL context is costly to make)."""
    with Renderer() as r:
        yield r

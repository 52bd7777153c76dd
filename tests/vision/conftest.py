"""Fixtures of the vision-core tests (tests/vision)."""

from tests.support.render import renderer  # noqa: F401  (a fixture)

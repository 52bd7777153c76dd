"""Fixtures of the object catalogue's tests (tests/objects)."""

from tests.support.render import renderer  # noqa: F401  (a fixture)

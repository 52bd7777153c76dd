"""Fixtures of the training tests (tests/training)."""

from tests.support.render import renderer  # noqa: F401  (a fixture)

"""Fixtures of the evaluation tests (tests/evaluation)."""

from tests.support.render import renderer  # noqa: F401  (a fixture)

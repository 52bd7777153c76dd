"""Fixtures of the service tests (tests/service)."""

from __future__ import annotations

import os

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")  # before pyrender is imported

import pytest  # noqa: E402

from tests.support.service import make_model  # noqa: E402


@pytest.fixture(scope="session")
def still_model(tmp_path_factory):
    """A random-init lite checkpoint that always predicts zero motion."""
    return make_model(tmp_path_factory.mktemp("models") / "still.pt", still=True)


@pytest.fixture(scope="session")
def random_model(tmp_path_factory):
    """A random-init lite checkpoint (its predictions trip the loss criterion)."""
    return make_model(tmp_path_factory.mktemp("models") / "random.pt", still=False)


@pytest.fixture(scope="session")
def recording(tmp_path_factory):
    """A 1 s synthetic recording of two objects (320x240 to keep it quick)."""
    from vipose.datagen.synth import SynthConfig, synthesize

    path = tmp_path_factory.mktemp("rec") / "two.mcap"
    synthesize(SynthConfig(seconds=1.0, objects=("sugar_box", "tomato_soup_can"), width=320,
                           height=240, fx=305.0, fy=305.0), path)
    return path

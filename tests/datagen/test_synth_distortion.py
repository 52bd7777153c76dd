"""Distorted synthetic recordings: the lens bends the frames, the camera info says so (or,
when asked, hides it), and undistorting a frame gives the pinhole twin's frame back."""

from __future__ import annotations

import numpy as np
import pytest

from vipose.datagen.sequences import load_sequence
from vipose.datagen.synth import SynthConfig, synthesize
from vipose.datagen.synth_cli import main as synth_main

pytestmark = [pytest.mark.render, pytest.mark.timeout(120)]

EUROC = (-0.28, 0.074, 0.0002, 0.00002, 0.0)
SMALL = dict(objects=("cracker_box",), seconds=0.12, seed=3, width=160, height=120, fx=150.0,
             fy=150.0, pixel_noise=0.0, jpeg_quality=95)


def test_distorted_frames_undistort_to_the_pinhole_twin(tmp_path):
    synthesize(SynthConfig(**SMALL), tmp_path / "twin.mcap")
    synthesize(SynthConfig(**SMALL, distortion=EUROC), tmp_path / "lens.mcap")
    synthesize(SynthConfig(**SMALL, distortion=EUROC, distortion_in_info=False),
               tmp_path / "hidden.mcap")
    twin, lens = load_sequence(tmp_path / "twin.mcap"), load_sequence(tmp_path / "lens.mcap")
    hidden = load_sequence(tmp_path / "hidden.mcap")
    assert twin.intr.distortion_model == "none"
    assert lens.intr.distortion_model == "plumb_bob" and lens.intr.D == EUROC
    assert hidden.intr.distortion_model == "none"
    np.testing.assert_array_equal(lens.gt["cracker_box"], twin.gt["cracker_box"])  # same poses
    c = (slice(4, 116), slice(4, 156))  # the lens moves the edges most
    ref = twin.image(0).astype(float)
    raw = hidden.image(0).astype(float)  # the distorted frame as it was recorded
    und = lens.image(0).astype(float)  # the same frame, undistorted on decode
    err_raw, err = np.abs(raw[c] - ref[c]).mean(), np.abs(und[c] - ref[c]).mean()
    assert err < 0.5 * err_raw, (err, err_raw)
    lens.undistort = False
    np.testing.assert_array_equal(lens.image(0), hidden.image(0))


def test_synth_cli_distortion_flags(tmp_path, capsys):
    assert synth_main(["--out", str(tmp_path / "x.mcap"), "--distortion-not-in-info"]) == 2
    assert "goes with --distortion" in capsys.readouterr().err

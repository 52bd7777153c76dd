"""The README's main job, end to end: synth -> service -> replay -> pose client -> report.

Runs scripts/demo.py as a new user would (a subprocess), short (2 s of recording),
with a random-init model so that the test does not depend on the shipped weights'
quality: it checks the plumbing and the report, not the accuracy.
"""

import subprocess
import sys
from pathlib import Path

import pytest

from vipose.service.vision import network

ROOT = Path(__file__).resolve().parents[2]

pytestmark = [pytest.mark.render, pytest.mark.zenoh]


@pytest.mark.timeout(400)
def test_demo_end_to_end(tmp_path):
    model = tmp_path / "random.pt"
    network.save_checkpoint(model, network.VIPoseNet(network.lite_config()), {})
    out = tmp_path / "demo"
    r = subprocess.run([sys.executable, str(ROOT / "scripts" / "demo.py"), "--out", str(out),
                        "--seconds", "2", "--model", str(model)],
                       capture_output=True, text=True, timeout=380)
    assert r.returncode == 0, r.stderr[-3000:]
    report = (out / "report.md").read_text()
    assert "| **pooled** |" in report and "frames_in=50" in report
    for m in ("vipose", "visual", "imu", "constant"):
        assert f"| {m} |" in report
    for f in ("accuracy_adds.png", "contact_sheet.png", "service.log"):
        assert (out / f).stat().st_size > 0
    # every process the demo started is gone (they all carry its --out path)
    left = subprocess.run(["pgrep", "-f", str(out)], capture_output=True, text=True)
    assert left.stdout.strip() == "", f"processes left running: {left.stdout}"

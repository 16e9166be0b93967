"""The default end-to-end job runs collect -> train -> evaluate -> report (smoke-sized here)."""

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_default_job_writes_an_honest_report(tmp_path):
    out = tmp_path / "job"
    res = subprocess.run([sys.executable, "-m", "apps", "job", "--demos", "1", "--train-steps", "2", "--episodes",
                          "1", "--max-eval-steps", "8", "--workers", "1", "--out", str(out)],
                         cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-3000:]
    report = (out / "report.md").read_text()
    assert "success rate" in report and "2 optimizer steps" in report
    assert (out / "loss.png").stat().st_size > 0 and (out / "eval" / "episode_000.mp4").stat().st_size > 0

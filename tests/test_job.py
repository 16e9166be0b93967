"""The default end-to-end job runs collect -> train -> evaluate -> report (smoke-sized here)."""

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_default_job_writes_an_honest_report(tmp_path):
    out = tmp_path / "job"
    res = subprocess.run([sys.executable, "-m", "apps", "job", "--demos", "1", "--train-steps", "2", "--episodes",
                          "1", "--max-eval-steps", "8", "--workers", "1", "--train-processes", "2", "--out", str(out)],
                         cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-3000:]
    report = (out / "report.md").read_text()
    assert "success rate" in report and "2 optimizer steps" in report
    assert "2 processes" in report  # --train-processes 2: distributed.launch's DDP processes (gloo)
    assert "# E3Flow default job: StackBlocks-v1" in report and "stack_blocks_1demos_dart.hdf5" in report  # defaults
    assert (out / "loss.png").stat().st_size > 0 and (out / "eval" / "episode_000.mp4").stat().st_size > 0


def test_job_validation_selects_best_on_disjoint_seeds(tmp_path):
    """Twin validation from VALID_SEED during training picks checkpoints/best, which the job then evaluates; a demo
    file collected on a validation seed is refused before training."""
    import h5py
    import pytest

    from apps.job import DEMO_NOISE, demo_file_path, run_job
    from envs.seeds import VALID_SEED
    from test_train import make_file

    out = tmp_path / "job"
    out.mkdir()
    data = make_file(demo_file_path(out, "stack_blocks", 3, *DEMO_NOISE["stack_blocks"]))  # reused when complete
    result = run_job("stack_blocks", 3, 5.0, 1, out, workers=1, max_eval_steps=4, train_steps=2, valid_episodes=1)
    lines = [json.loads(line) for line in (out / "run" / "log.jsonl").read_text().splitlines()]
    assert "eval_success" in lines[-1] and "valid_pos_mm" in lines[-1]  # validated at the end of training
    assert lines[-1]["valid_image_effect_mm"] > 0  # its FEM policy's chunks move with the wrist image
    assert (out / "run" / "checkpoints" / "best" / "model.safetensors").is_file() and result["step"] == 2
    with h5py.File(data, "a") as f:
        f["data/demo_1"].attrs["seed"] = VALID_SEED
    with pytest.raises(ValueError, match="collection and validation seeds overlap"):
        run_job("stack_blocks", 3, 5.0, 1, out, workers=1, train_steps=4, valid_episodes=1)


def test_overfit_check_replays_the_trained_demos_own_seeds(tmp_path):
    from apps.overfit import run_overfit
    from test_train import make_file

    data = make_file(tmp_path / "d.hdf5", n_demos=4)
    result = run_overfit(data, "stack_blocks", 2, 5.0, tmp_path / "overfit", train_steps=2, max_eval_steps=4,
                         workers=1)
    summary = json.loads(Path(result["summary"]).read_text())
    assert result["step"] == 2 and len(result["demos"]) == 2
    # the seeds of exactly the demos it trained on (make_file gives demo_i seed i), one episode each
    assert result["seeds"] == sorted(int(n.split("_")[-1]) for n in result["demos"])
    assert [e["seed"] for e in summary["episodes_detail"]] == result["seeds"]

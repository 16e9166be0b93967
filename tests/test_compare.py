"""e3flow compare: the method table, a tiny end-to-end grid that resumes without redoing work, skipped cells, the
table's numbers from summary.json, and a MimicGen file as a task."""

import json
import shutil
from pathlib import Path

import h5py
import pytest

from apps import compare
from apps.cli import build_parser
from apps.job import DEMO_NOISE, JOB_OBS_STEPS, collect_demos, demo_file_path
from e3flow.errors import UserError
from envs import TASK_ENVS
from envs.seeds import EVAL_SEED


def spec(out: Path, **kw) -> compare.Spec:
    base = dict(tasks=compare.parse_tasks("storing_toys"), methods=["e3flow", "dp3", "dp"], demos=[1], seeds=[0],
                tilts=[0.0, 10.0], train_minutes=None, train_steps=2, episodes=1, out=out, workers=1,
                max_eval_steps=5, processes=1)
    return compare.Spec(**{**base, **kw})


@pytest.fixture(scope="module")
def storing_toys_file(tmp_path_factory) -> Path:
    """Two scripted StoringToys demos (one for training, one held out): the file compare collects for --demos 1."""
    folder = tmp_path_factory.mktemp("compare_data")
    path = demo_file_path(folder, "storing_toys", 2, *DEMO_NOISE["storing_toys"])
    collect_demos("storing_toys", 2, path, 1, *DEMO_NOISE["storing_toys"])  # the job's and compare's own call
    return path


def test_method_table_maps_to_train_config_values(tmp_path):
    s = spec(tmp_path, train_steps=None, train_minutes=30.0)
    data = tmp_path / "d.hdf5"
    cfg = {m: compare.train_config(s, compare.Cell(s.tasks[0], m, 10, 2), data) for m in compare.METHODS}
    assert (cfg["e3flow"].architecture, cfg["e3flow"].method, cfg["e3flow"].fusion) == \
        ("e3flow", "rectified_flow", "fem")
    assert (cfg["sdp"].architecture, cfg["sdp"].method, cfg["sdp"].fusion) == ("e3flow", "ddpm", "fem")
    assert (cfg["sdp_ddim"].architecture, cfg["sdp_ddim"].method) == ("e3flow", "ddim")
    assert (cfg["e3flow_pcd"].method, cfg["e3flow_pcd"].fusion) == ("rectified_flow", "none")
    assert cfg["e3flow_cat"].fusion == "cat" and cfg["meanflow"].method == "meanflow"
    assert cfg["e3flow_wrist"].wrist_vectors == 4 and cfg["e3flow"].wrist_vectors is None
    assert (cfg["dp"].architecture, cfg["dp"].method) == ("dp", "ddpm")
    assert (cfg["dp3"].architecture, cfg["dp3"].method) == ("dp3", "ddim")
    for c in cfg.values():  # the default job's recipe, the cell's subset, seed and budget
        assert (c.batch_size, c.lr, c.warmup_steps, c.checkpoint_every, c.epochs) == (16, 3e-3, 50, 1, 10_000)
        assert c.n_obs_steps == JOB_OBS_STEPS == 1
        assert (c.n_demos, c.seed, c.max_minutes, c.max_steps, c.preset) == (10, 2, 30.0, None, "cpu")
        assert c.out.endswith("runs/storing_toys/" + c.out.split("/")[-2] + "/10demos_seed2")
    # the file's training split holds the largest demo count (collect holds ~10% out)
    assert compare.demos_to_collect(50) == 56 and 56 - compare.valid_count(56) == 50
    assert [compare.demos_to_collect(n) for n in (1, 2, 10)] == [1, 3, 11]  # a 1-demo file holds none out


@pytest.mark.parametrize("argv, message", [
    (["--methods", "e3flow,diffusion"], "unknown method.*diffusion.*e3flow, sdp, sdp_ddim"),
    (["--tasks", "stacking"], "unknown task 'stacking'.*stack_blocks"),
    (["--demos", "10,0"], "--demos 10,0: '0' must be"),
    (["--seeds", "0,,1"], "without empty items"),
    (["--tilt-deg", "0,ten"], "'ten' is not a number"),
    (["--train-steps", "0"], "--train-steps 0"),
    (["--episodes", "0"], "--episodes 0"),
    (["--train-processes", "0"], "--train-processes 0: must be at least 1"),
    (["--noise-pos", "-0.001"], "--noise-pos -0.001: must be >= 0"),
])
def test_bad_input_is_one_clear_error(argv, message, tmp_path):
    args = build_parser().parse_args(["compare", *argv, "--out", str(tmp_path)])
    with pytest.raises(UserError, match=message):
        compare.spec_from_args(args)


def test_demo_files_are_found_by_their_execution_noise(tmp_path):
    """A file collected without noise is not reused for cells with it, nor the reverse; by default each task's
    demos have its own noise (BottlePlace's none: its expert fails most episodes with the others')."""
    assert set(DEMO_NOISE) == set(TASK_ENVS)
    (tmp_path / "data").mkdir()
    for task, n, noise in (("storing_toys", 56, 0.006), ("storing_toys", 12, 0.0), ("bottle_place", 20, 0.006),
                           ("bottle_place", 8, 0.0)):
        demo_file_path(tmp_path / "data", task, n, noise, noise).write_bytes(b"")
    storing_toys, bottle_place = compare.parse_tasks("storing_toys,bottle_place")
    assert list(compare.twin_files(spec(tmp_path), storing_toys)) == [56]
    assert list(compare.twin_files(spec(tmp_path), bottle_place)) == [8]
    assert list(compare.twin_files(spec(tmp_path, noise_pos=0.0, noise_rot_deg=0.0), storing_toys)) == [12]
    assert list(compare.twin_files(spec(tmp_path, noise_pos=0.006), bottle_place)) == [20]


def test_a_shard_does_not_collect(tmp_path, monkeypatch):
    monkeypatch.setattr(compare, "collect_demos", lambda *a, **k: pytest.fail("a shard collected"))
    with pytest.raises(UserError, match="--collect-only"):
        compare.run_compare(spec(tmp_path / "cmp", shard=(1, 4)))


def test_tiny_grid_end_to_end_then_resumes_without_redoing_anything(tmp_path, storing_toys_file, monkeypatch):
    out = tmp_path / "cmp"
    (out / "data").mkdir(parents=True)
    shutil.copy(storing_toys_file, out / "data" / storing_toys_file.name)  # a complete file: reused, not collected
    results = compare.run_compare(spec(out, processes=2))  # each cell trains as the job does, in 2 DDP processes
    rows = {(r["method"], r["tilt_deg"]): r for r in results["rows"]}
    assert set(rows) == {(m, t) for m in ("e3flow", "dp3", "dp") for t in (0.0, 10.0)}
    for method in ("e3flow", "dp3", "dp"):  # the collected file has the head camera image DP reads
        folder = out / "runs" / "storing_toys" / method / "1demos_seed0"
        trained = json.loads((folder / "trained.json").read_text())
        assert trained["step"] == 2 and trained["train_demos"] == 1 and trained["max_steps"] == 2
        assert trained["processes"] == 2
        for tilt in (0, 10):
            summary = json.loads((folder / f"eval_tilt{tilt}" / "summary.json").read_text())
            row = rows[(method, float(tilt))]
            assert summary["tilt_deg"] == tilt and summary["episodes_detail"][0]["seed"] == EVAL_SEED
            assert row["status"] == "done" and row["episodes"] == 1 and row["train_steps"] == 2
            assert row["success_ci95"] == summary["success_ci95"]  # the interval is the summary's
            assert row["latency_ms_per_chunk"] == summary["latency_ms_per_chunk"] and row["stages"] == summary["stages"]
    table = (out / "table.md").read_text()
    assert "2 optimizer steps" in table and "split over 2 training processes" in table
    assert "NOT equal compute" in table and "context, not a target" in table
    assert "| storing_toys | e3flow | 1 | 10 | 0/1 |" in table or "| storing_toys | e3flow | 1 | 10 | 1/1 |" in table
    assert "## Tilted table" in table and "## Data efficiency" not in table and "real arm 70" in table
    assert f"- demo files: `{storing_toys_file.name}`" in table and storing_toys_file.name.endswith("_dart.hdf5")
    assert json.loads((out / "results.json").read_text())["rows"] == results["rows"]

    # a second invocation trains nothing and evaluates nothing, and writes the same rows
    def refuse(*a, **k):
        raise AssertionError("a finished cell was trained or evaluated again")

    monkeypatch.setattr(compare, "Trainer", refuse)
    monkeypatch.setattr(compare, "evaluate", refuse)
    monkeypatch.setattr(compare, "collect_demos", refuse)
    again = compare.run_compare(spec(out, processes=2))
    assert [{k: v for k, v in r.items()} for r in again["rows"]] == results["rows"]
    # more episodes make the evaluations stale (and only those): the step is unchanged, nothing retrains
    calls = []
    monkeypatch.setattr(compare, "evaluate_cell", lambda s, c, t, f: calls.append((c.method, t)) or json.loads(
        (f / f"eval_tilt{t:g}" / "summary.json").read_text()))
    compare.run_compare(spec(out, episodes=2, methods=["e3flow"]))
    assert calls == [("e3flow", 0.0), ("e3flow", 10.0)]


def test_dp_on_a_file_without_the_head_image_is_skipped(tmp_path, storing_toys_file):
    out = tmp_path / "cmp"
    (out / "data").mkdir(parents=True)
    old = out / "data" / storing_toys_file.name
    shutil.copy(storing_toys_file, old)
    with h5py.File(old, "a") as f:  # as collected before format version 3
        for name in f["data"]:
            del f["data"][name]["obs"]["head_image"]
    rows = compare.run_compare(spec(out, methods=["dp"]))["rows"]
    assert [(r["tilt_deg"], r["status"], r["reason"]) for r in rows] == \
        [(t, "skipped", compare.DP_NO_HEAD_IMAGE) for t in (0.0, 10.0)]
    assert not (out / "runs" / "storing_toys" / "dp" / "1demos_seed0" / "trained.json").exists()


def write_cell(out: Path, method: str, demos: int, seed: int, tilt: float, wins: int, n: int, ci, step=100,
               outcomes: list[bool] | None = None):
    """A finished cell's files; its episodes succeed as ``outcomes`` says, or the first ``wins`` of them."""
    folder = out / "runs" / "stack_blocks" / method / f"{demos}demos_seed{seed}"
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "trained.json").write_text(json.dumps({"step": step, "epoch": 3, "train_seconds": 600.0,
                                                     "max_minutes": 10.0, "max_steps": None, "train_demos": demos}))
    outcomes = outcomes or [i < wins for i in range(n)]
    detail = [{"seed": EVAL_SEED + i, "success": won} for i, won in enumerate(outcomes)]
    summary = {"episodes": n, "tilt_deg": tilt, "success_rate": wins / n, "success_ci95": ci,
               "latency_ms_per_chunk": 120.0, "stages": {"reached": n, "placed": wins}, "episodes_detail": detail,
               "compare": {"checkpoint_step": step, "max_eval_steps": None}}
    (folder / f"eval_tilt{tilt:g}").mkdir(exist_ok=True)
    (folder / f"eval_tilt{tilt:g}" / "summary.json").write_text(json.dumps(summary))
    return folder


def test_table_from_the_cell_files_seeds_views_and_failures(tmp_path):
    out = tmp_path / "cmp"
    s = spec(out, tasks=compare.parse_tasks("stack_blocks"), methods=["e3flow", "sdp"], demos=[10, 25],
             seeds=[0, 1], tilts=[0.0], train_minutes=10.0, train_steps=None, episodes=4)
    write_cell(out, "e3flow", 25, 0, 0.0, 3, 4, [0.123, 0.456])
    write_cell(out, "e3flow", 25, 1, 0.0, 1, 4, [0.05, 0.7])
    write_cell(out, "e3flow", 10, 0, 0.0, 2, 4, [0.111, 0.888])
    failed = out / "runs" / "stack_blocks" / "sdp" / "25demos_seed0"
    failed.mkdir(parents=True)
    (failed / "failed.json").write_text(json.dumps({"error": "non-finite loss (nan) at step 7"}))
    results = compare.write_results(s, compare.plan(s), {})
    rows = {(r["method"], r["demos"]): r for r in results["rows"]}
    pooled = rows[("e3flow", 25)]
    assert (pooled["successes"], pooled["episodes"], pooled["success_rate"]) == (4, 8, 0.5)
    assert pooled["success_ci95"] == compare.wilson_interval(4, 8)  # several seeds: the pooled episodes
    assert [p["success_rate"] for p in pooled["per_seed"]] == [0.75, 0.25]
    assert pooled["stages"] == {"reached": 8, "placed": 4} and pooled["train_minutes"] == 10.0
    one = rows[("e3flow", 10)]  # seed 1 not run yet: pending, the interval is seed 0's summary's
    assert one["success_ci95"] == [0.111, 0.888] and one["status"] == "done, pending"
    assert rows[("sdp", 25)]["status"] == "failed, pending" and "non-finite" in rows[("sdp", 25)]["reason"]
    assert rows[("sdp", 10)]["status"] == "pending"
    table = (out / "table.md").read_text()
    assert "11-89%" in table and "equal training minutes" in table and "## Data efficiency" in table
    # the view: columns 10 then 25 demos, each with its interval
    assert f"| stack_blocks | e3flow | 50% (11-89%) | 50% ({compare._interval(pooled)}) |" in table
    assert "MimicGen avg 79.0" in table and "placed 4" in table
    assert "real arm 95" in table and "real arm 85" in table


def test_paired_table_pairs_the_same_training_seed_and_episode(tmp_path):
    out = tmp_path / "cmp"
    s = spec(out, tasks=compare.parse_tasks("stack_blocks"), methods=["e3flow", "sdp", "dp3", "dp"], demos=[25],
             seeds=[0, 1], tilts=[0.0], train_minutes=10.0, train_steps=None, episodes=10)
    write_cell(out, "e3flow", 25, 0, 0.0, 8, 10, [0.5, 0.9])  # episodes 0-7 succeed
    write_cell(out, "e3flow", 25, 1, 0.0, 2, 10, [0.1, 0.5])  # episodes 0-1
    write_cell(out, "dp3", 25, 0, 0.0, 1, 10, [0.0, 0.4], outcomes=[False] * 9 + [True])
    write_cell(out, "sdp", 25, 1, 0.0, 2, 10, [0.1, 0.5], outcomes=[False, True, True] + [False] * 7)  # seed 0 pending
    paired = {r["method"]: r for r in compare.write_results(s, compare.plan(s), {})["paired"]}
    assert set(paired) == {"dp3", "sdp"}  # dp has no finished cell: no pairs
    dp3 = paired["dp3"]
    assert (dp3["seeds"], dp3["pairs"], dp3["both"], dp3["only_reference"], dp3["only_method"], dp3["neither"]) == \
        ([0], 10, 0, 8, 1, 1)
    assert dp3["p_mcnemar"] == compare.mcnemar_exact_p(8, 1) == 20 / 512
    sdp = paired["sdp"]  # only seed 1 is paired: seed 0 of e3flow met no sdp cell
    assert (sdp["seeds"], sdp["pairs"], sdp["both"], sdp["only_reference"], sdp["only_method"]) == ([1], 10, 1, 1, 1)
    table = (out / "table.md").read_text()
    assert "## Paired on the same episodes: e3flow against each method" in table
    assert "| stack_blocks | 25 | 0 | dp3 | 0 | 10 | 0 | 8 | 1 | 1 | 0.039 |" in table


def test_mimicgen_file_trains_without_collecting_and_reports_eval_skipped(tmp_path, monkeypatch):
    from test_train import make_file

    data = make_file(tmp_path / "Stack_D1.hdf5", n_demos=3)
    with h5py.File(data, "a") as f:
        f["data"].attrs["env_args"] = json.dumps({"env_name": "Stack_D1"})
    monkeypatch.setattr(compare, "robosuite_importable", lambda: False)
    monkeypatch.setattr(compare, "collect_demos", lambda *a, **k: pytest.fail("collected for a MimicGen task"))
    out = tmp_path / "cmp"
    results = compare.run_compare(spec(out, tasks=compare.parse_tasks(f"mimicgen:{data}"), methods=["e3flow"]))
    rows = {r["tilt_deg"]: r for r in results["rows"]}
    assert rows[0.0]["reason"] == compare.ROBOSUITE_MISSING and rows[10.0]["reason"] == compare.NO_TILT_IN_ROBOSUITE
    trained = json.loads((out / "runs" / "mimicgen_Stack_D1" / "e3flow" / "1demos_seed0" / "trained.json").read_text())
    assert trained["step"] == 2 and not (out / "data").exists()
    assert rows[0.0]["paper"] == "MimicGen Stack_D1 100"

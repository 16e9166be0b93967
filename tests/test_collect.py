"""envs/collect.py: the file layout, replay from the recorded seed, resuming after an interruption."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import gymnasium as gym
import h5py
import numpy as np
import pytest

import envs  # noqa: F401
from e3flow.errors import run_main
from envs.collect import main as collect_main
from envs.collect import output_lock
from envs.experts.noise import ExecutionNoise
from envs.tasks import TASKS_REVISION

ROOT = Path(__file__).resolve().parents[1]
SEED = 2  # seeds 2 and 3 are expert successes in collect's one-thread workers (slopes of 35 and 40 degrees);
# contact-rich episodes are chaotic (the thread count alone can flip one), so the asserts do not rely on it
OBS = {"point_cloud": ((1024, 6), np.float32), "robot0_eye_in_hand_image": ((84, 84, 3), np.uint8),
       "robot0_eef_pos": ((3,), np.float32), "robot0_eef_quat": ((4,), np.float32),
       "robot0_gripper_qpos": ((2,), np.float32), "head_image": ((84, 84, 3), np.uint8)}
MARKER = [-1.0, -1.0]  # finger openings no episode records: planted in a saved part, found in the output if reused


def collect(out, *extra, wait=True, task="stack_blocks", seed=SEED):
    cmd = [sys.executable, "envs/collect.py", "--task", task, "--num-demos", "2", "--seed", str(seed),
           "--out", str(out), *extra]
    if not wait:
        return subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    return subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=600)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("collect") / "stack_blocks.hdf5"
    # interrupt the first run once its first episode is saved, then re-run with the same arguments
    proc = collect(out, wait=False)
    parts = out.with_name(out.name + ".parts")
    deadline = time.time() + 300

    def successes():
        return [p for p in sorted(parts.glob("seed_*[0-9].npz")) if np.load(p)["success"]]

    while time.time() < deadline and not successes():
        time.sleep(0.2)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert successes() and not out.exists(), "the interrupted run must leave no output file"
    assert out.with_name(out.name + ".lock").is_file()  # left by the killed run: the re-run takes it over
    marked = successes()[0]
    with np.load(marked) as z:
        arrays = dict(z)
    arrays["robot0_gripper_qpos"][-1] = MARKER
    np.savez(marked, **arrays)
    res = collect(out)
    assert res.returncode == 0, res.stderr[-3000:]
    return out, int(marked.stem.split("_")[1]), json.loads(res.stdout.strip().splitlines()[-1])


def test_layout(dataset):
    out, _, summary = dataset
    assert summary["demos"] == 2 and not out.with_name(out.name + ".parts").exists()
    assert not out.with_name(out.name + ".lock").exists()
    with h5py.File(out) as f:
        data = f["data"]
        env_args = json.loads(data.attrs["env_args"])
        assert env_args["env_name"] == "StackBlocks-v1" and env_args["env_kwargs"]["control_freq"] == 10
        assert env_args["tasks_revision"] == TASKS_REVISION  # which scenes the episodes come from
        seeds = [int(data[n].attrs["seed"]) for n in data]
        assert list(data) == ["demo_0", "demo_1"] and seeds == sorted(seeds) and seeds[0] >= SEED
        assert data.attrs["num_attempts"] == seeds[-1] - SEED + 1  # every seed up to the last kept one
        total = 0
        for name in data:
            g = data[name]
            T = g.attrs["num_samples"]
            total += T
            assert g["actions"].shape == (T, 10) and g["actions"].dtype == np.float32
            assert sorted(g["obs"]) == sorted(OBS)
            for key, (shape, dtype) in OBS.items():
                assert g["obs"][key].shape == (T, *shape) and g["obs"][key].dtype == dtype, key
        assert data.attrs["total"] == total
        assert list(f["mask/train"][:]) == [b"demo_0"] and list(f["mask/valid"][:]) == [b"demo_1"]


def test_resume_reused_the_saved_episode(dataset):
    out, marked_seed, _ = dataset
    with h5py.File(out) as f:
        demo = next(g for g in f["data"].values() if g.attrs["seed"] == marked_seed)
        np.testing.assert_array_equal(demo["obs/robot0_gripper_qpos"][-1], MARKER)  # read from the part, not re-run


def test_replaying_the_actions_from_the_recorded_seed_succeeds(dataset):
    out, _, _ = dataset
    with h5py.File(out) as f:
        assert replay_succeeds("StackBlocks-v1", f["data/demo_1"])


def replay_succeeds(env_id, group) -> bool:
    env = gym.make(env_id)
    try:
        obs, _ = env.reset(seed=int(group.attrs["seed"]))
        np.testing.assert_array_equal(obs["point_cloud"][0].numpy(), group["obs/point_cloud"][0])
        for a in group["actions"][:]:
            obs, _, _, _, info = env.step(a)
        return bool(info["success"][0])
    finally:
        env.close()


@pytest.mark.parametrize("task,env_id,seed", [("storing_toys", "StoringToys-v1", 1), ("bottle_place", "BottlePlace-v1", 0),
                                              ("assembly", "Assembly-v1", 0)])
def test_other_tasks_collect_and_replay(tmp_path, task, env_id, seed):
    out = tmp_path / f"{task}.hdf5"
    res = collect(out, task=task, seed=seed)
    assert res.returncode == 0, res.stderr[-3000:]
    with h5py.File(out) as f:
        assert json.loads(f["data"].attrs["env_args"])["env_name"] == env_id and list(f["data"]) == ["demo_0", "demo_1"]
        for key, (shape, dtype) in OBS.items():
            arr = f["data/demo_0/obs"][key]
            assert arr.shape[1:] == shape and arr.dtype == dtype, key
        assert replay_succeeds(env_id, f["data/demo_1"])


def test_execution_noise_moves_the_arm_off_the_expert_path_and_records_the_experts_actions(tmp_path):
    out = tmp_path / "noisy.hdf5"
    res = collect(out, "--noise-pos", "0.006", "--noise-rot-deg", "3", task="storing_toys", seed=1)
    assert res.returncode == 0, res.stderr[-3000:]
    with h5py.File(out) as f:
        noise = json.loads(f["data"].attrs["env_args"])["execution_noise"]
        assert noise["pos_m"] == 0.006 and noise["rot_deg"] == 3.0
        demo = f["data/demo_0"]
        seed, actions, eef = int(demo.attrs["seed"]), demo["actions"][:], demo["obs/robot0_eef_pos"][:]
    env = gym.make("StoringToys-v1")
    try:
        def eef_path(perturb):
            obs, _ = env.reset(seed=seed)
            path = [obs["robot0_eef_pos"][0].numpy()]
            for a in actions[:-1]:
                obs, *_ = env.step(perturb(a))
                path.append(obs["robot0_eef_pos"][0].numpy())
            return np.array(path)
        # the file's observations are the noisy execution of its actions, which are the expert's (not executed as such)
        np.testing.assert_allclose(eef_path(ExecutionNoise(seed, noise["pos_m"], noise["rot_deg"], noise["tau_steps"])),
                                   eef, atol=1e-5)
        assert np.abs(eef_path(lambda a: a) - eef).max() > 0.003
    finally:
        env.close()


def test_mistyped_task_and_unwritable_path_are_refused_before_work(tmp_path):
    def run(*args):
        return subprocess.run([sys.executable, "envs/collect.py", "--num-demos", "1", *args], cwd=ROOT,
                              capture_output=True, text=True, timeout=120)

    res = run("--task", "stack_block", "--out", str(tmp_path / "a.hdf5"))
    assert res.returncode != 0 and "invalid choice: 'stack_block'" in res.stderr and not (tmp_path / "a.hdf5").exists()
    (tmp_path / "file").write_text("")
    res = run("--task", "stack_blocks", "--out", str(tmp_path / "file" / "a.hdf5"))
    assert res.returncode != 0 and "a file is in the way" in res.stderr


def refused(capsys, *args) -> str:
    """collect's one-line error (exit code 2) for ARGS, in this process (it fails before any work)."""
    assert run_main(collect_main, ["--task", "stack_blocks", "--num-demos", "1", *args]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    return err


def test_a_finished_file_is_never_replaced_without_overwrite(dataset, capsys):
    out, _, _ = dataset
    before = out.read_bytes()
    assert "exists; pass --overwrite" in refused(capsys, "--out", str(out))  # today's bug: --num-demos 1 replaced it
    assert out.read_bytes() == before


def test_folder_out_and_negative_seed_are_one_line_errors(tmp_path, capsys):
    (tmp_path / "d.hdf5").mkdir()
    assert f"--out {tmp_path / 'd.hdf5'}: is a folder" in refused(capsys, "--out", str(tmp_path / "d.hdf5"),
                                                                  "--overwrite")
    assert "--seed must be >= 0, got -1" in refused(capsys, "--out", str(tmp_path / "a.hdf5"), "--seed", "-1")
    assert not (tmp_path / "a.hdf5.parts").exists()


def test_a_second_run_on_the_same_out_is_stopped_by_the_lock(tmp_path, capsys):
    out = tmp_path / "a.hdf5"
    lock = tmp_path / "a.hdf5.lock"
    with output_lock(out):
        assert lock.read_text() == str(os.getpid())
        err = refused(capsys, "--out", str(out))
        assert f"{lock}: another run (pid {os.getpid()}) is writing {out}" in err
        assert lock.read_text() == str(os.getpid())
    assert not lock.exists()
    gone = subprocess.Popen(["true"])
    gone.wait()  # a pid that no longer runs: its lock is stale and taken over
    lock.write_text(str(gone.pid))
    with output_lock(out):
        assert lock.read_text() == str(os.getpid())
    assert not lock.exists()

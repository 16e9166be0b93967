"""Training on a tiny generated demonstration file: the loss falls, checkpoints resume exactly, eval runs them."""

import itertools
import json
import math
import os
import signal
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch

from apps.cli import training_seeds
from e3flow.dataset import DemoDataset
from e3flow.errors import UserError, run_main
from e3flow.policy import E3FlowPolicy
from e3flow.stop_requests import TrainingInterrupted
from e3flow.train import EMA, TrainConfig, Trainer, ema_decay_at, image_effect, lr_factor, validation_errors

ROOT = Path(__file__).resolve().parents[1]


def make_file(path: Path, n_demos: int = 3, T: int = 20) -> Path:
    """Demos in the collect.py layout: the gripper moves in a straight line; the cloud is a noisy blob."""
    rng = np.random.default_rng(0)
    with h5py.File(path, "w") as f:
        for i in range(n_demos):
            g = f.create_group(f"data/demo_{i}")
            start = np.array([0.3, 0.0, 0.1]) + rng.uniform(-0.05, 0.05, 3)
            pos = start + np.linspace(0, 1, T)[:, None] * np.array([0.05, 0.03, -0.04])
            cols = np.tile([1, 0, 0, 0, -1, 0], (T, 1))  # pointing down
            grip = np.where(np.arange(T) < T // 2, 0.035, 0.0)[:, None]
            g.create_dataset("actions", data=np.hstack([pos, cols, grip]).astype(np.float32))
            g.attrs["seed"], g.attrs["num_samples"] = i, T
            cloud = np.concatenate([rng.normal([0.3, 0, 0.05], 0.05, (T, 1024, 3)), rng.uniform(0, 1, (T, 1024, 3))], -1)
            g.create_dataset("obs/point_cloud", data=cloud.astype(np.float32))
            g.create_dataset("obs/robot0_eye_in_hand_image", data=rng.integers(0, 255, (T, 84, 84, 3), dtype=np.uint8))
            g.create_dataset("obs/robot0_eef_pos", data=pos.astype(np.float32))
            g.create_dataset("obs/robot0_eef_quat", data=np.tile([1.0, 0, 0, 0], (T, 1)).astype(np.float32))
            g.create_dataset("obs/robot0_gripper_qpos", data=np.hstack([grip, grip]).astype(np.float32))
        f["data"].attrs["env_args"] = json.dumps({"env_name": "StackBlocks-v1"})
        f.create_dataset("mask/train", data=np.array([f"demo_{i}" for i in range(n_demos - 1)], dtype="S"))
        f.create_dataset("mask/valid", data=np.array([f"demo_{n_demos - 1}"], dtype="S"))
    return path


def test_dataset_windows_padding_split_and_errors(tmp_path):
    path = make_file(tmp_path / "d.hdf5")
    ds = DemoDataset(path, horizon=16, n_obs_steps=2, split="train")
    assert len(ds.demos) == 2 and len(ds) == 2 * 20  # one sample per step, the first padded at the start
    s = ds[0]
    assert s["point_cloud"].shape == (2, 1024, 6) and s["robot0_eye_in_hand_image"].shape == (2, 3, 84, 84)
    assert s["action"].shape == (16, 10) and s["robot0_eye_in_hand_image"].max() <= 1.0
    assert torch.equal(s["robot0_eef_pos"][0], s["robot0_eef_pos"][1])  # padded by repeating the first step
    last = ds[len(ds) // 2 - 1]
    assert torch.equal(last["action"][-1], last["action"][-2])  # padded by repeating the last action
    assert len(DemoDataset(path, split="valid").demos) == 1
    assert DemoDataset(path, split="all", n_demos=2, seed=1).demos[0]["action"].shape == (20, 10)
    with h5py.File(path, "a") as f:
        del f["data/demo_0/obs/robot0_eef_quat"]
    with pytest.raises(KeyError, match="robot0_eef_quat"):
        DemoDataset(path)


def test_augmentation_turns_the_scene_about_the_robot_base(tmp_path):
    ds = DemoDataset(make_file(tmp_path / "d.hdf5"), augment=True)
    a, plain = ds[5], DemoDataset(tmp_path / "d.hdf5")[5]
    c, c_aug = plain["robot0_eef_pos"][-1], a["robot0_eef_pos"][-1]
    # about the base (the origin): heights and distances to it stay, the gripper moves with the scene
    torch.testing.assert_close(a["action"][:, :3].norm(dim=-1), plain["action"][:, :3].norm(dim=-1), atol=1e-5, rtol=0)
    torch.testing.assert_close(a["point_cloud"][..., 2], plain["point_cloud"][..., 2])
    assert (c_aug - c).norm() > 1e-3
    # and rigidly: distances to the gripper stay too (the precomputed point graphs rely on it)
    torch.testing.assert_close((a["action"][:, :3] - c_aug).norm(dim=-1), (plain["action"][:, :3] - c).norm(dim=-1),
                               atol=1e-5, rtol=0)
    torch.testing.assert_close((a["point_cloud"][..., :3] - c_aug).norm(dim=-1),
                               (plain["point_cloud"][..., :3] - c).norm(dim=-1), atol=1e-5, rtol=0)


def test_point_graphs_are_each_frames_graph_seen_from_the_windows_gripper_and_crops_keep_the_pixels(tmp_path):
    import functools

    from e3flow.model.point_encoder import point_graph

    graph = functools.partial(point_graph, points=(64, 32), k=8)
    ds = DemoDataset(make_file(tmp_path / "d.hdf5"), augment=True, point_graph=graph)
    plain = DemoDataset(tmp_path / "d.hdf5")
    for i in (0, 7, len(ds) - 1):  # the padded first window, one inside, the last
        s, p = ds[i], plain[i]
        centre = p["robot0_eef_pos"][-1]
        want = graph(p["point_cloud"][..., :3] - centre)
        assert s["point_graph"].shape == (2, (64 + 32) * 9) and torch.equal(s["point_graph"].long(), want)
        # a random 76 x 76 window of the frame's own pixels, not a resized frame
        img, full = s["robot0_eye_in_hand_image"], p["robot0_eye_in_hand_image"]
        assert img.shape == (2, 3, 76, 76)
        assert any(torch.equal(img, full[..., y:y + 76, x:x + 76]) for y in range(9) for x in range(9))


def tensorboard_events(run: Path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    return EventAccumulator(str(run / "tensorboard")).Reload()


def step_losses(run: Path) -> list[float]:
    return [e.value for e in tensorboard_events(run).Scalars("train/loss")]


def test_training_lowers_the_loss_resumes_exactly_and_eval_runs(tmp_path):
    torch.set_num_threads(1)
    data = make_file(tmp_path / "d.hdf5")
    cfg = dict(data=str(data), batch_size=8, lr=1e-3, warmup_steps=1, epochs=50, fusion="none", augment=False,
               checkpoint_every=1)
    straight = Trainer(TrainConfig(**cfg, out=str(tmp_path / "straight"), max_steps=12))
    with torch.random.fork_rng():  # the probe leaves the training's random stream alone
        batch = next(iter(torch.utils.data.DataLoader(straight.train_set, batch_size=16)))

    def fixed_loss(policy):
        with torch.random.fork_rng(), torch.no_grad():
            torch.manual_seed(0)
            return policy(batch)[0].item()

    before = fixed_loss(straight.policy)
    straight.train()
    run = tmp_path / "run"
    # the same 12-step schedule, stopped inside the first epoch (5 batches) after 3 steps by a time budget of
    # 2.5 s on a clock that ticks 1 s per step
    Trainer(TrainConfig(**cfg, out=str(run), max_steps=12, max_minutes=2.5 / 60), clock=itertools.count().__next__).train()
    rng_saved = torch.get_rng_state()
    resumed = Trainer(TrainConfig(**cfg, out=str(run), max_steps=12))
    assert resumed.step == 3 and torch.equal(torch.get_rng_state(), rng_saved)  # same step, same RNG
    resumed.train()
    assert resumed.step == 12
    # 3 + 9 steps are the 12 straight ones: every loss, the raw and the EMA weights
    np.testing.assert_allclose(step_losses(run), step_losses(tmp_path / "straight"), rtol=1e-6)
    for a, b in ((straight.policy, resumed.policy), (straight.ema.model, resumed.ema.model)):
        for (name, x), y in zip(a.state_dict().items(), b.state_dict().values()):
            torch.testing.assert_close(y, x, rtol=1e-6, atol=1e-7, msg=lambda m: f"{name}: {m}")
    after = fixed_loss(resumed.policy)
    print(f"loss on a fixed batch: {before:.3f} -> {after:.3f}")
    assert after < 0.8 * before
    lines = [json.loads(l) for l in (run / "log.jsonl").read_text().splitlines()]
    assert lines[-1]["step"] == 12 and (run / "checkpoints" / "last" / "model.safetensors").is_file()
    events = tensorboard_events(run)
    steps = [e.step for e in events.Scalars("train/loss")]
    assert steps == list(range(1, 13))  # both runs, each step once, across the resume
    assert {"train/grad_norm", "train/lr", "epoch/loss", "epoch/valid_pos_mm"} <= set(events.Tags()["scalars"])
    assert {"valid_pos_mm", "valid_rot_deg", "valid_gripper_mm"} <= set(lines[-1])  # the held-out demo's errors
    assert all(math.isfinite(lines[-1][k]) and lines[-1][k] >= 0 for k in ("valid_pos_mm", "valid_rot_deg"))
    # and at the demos' gripper changes (each demo of make_file closes once), held out and on the training demos
    assert all(math.isfinite(lines[-1][f"{split}_event_pos_mm"]) for split in ("valid", "train"))
    assert "valid_image_effect_mm" not in lines[-1]  # fusion "none" reads no wrist image (image_effect)

    res = subprocess.run([sys.executable, "-m", "apps", "eval", "--checkpoint", str(tmp_path / "run"),
                          "--episodes", "1", "--max-steps", "9", "--record", "1"],
                         cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-3000:]
    summary = json.loads((tmp_path / "run" / "eval" / "summary.json").read_text())
    assert summary["episodes"] == 1 and summary["episodes_detail"][0]["steps"] == 9
    assert summary["latency_ms_per_chunk"] > 0 and (tmp_path / "run" / "eval" / "episode_000.mp4").stat().st_size > 0


def test_time_budget_is_the_runs_total_across_resumes(tmp_path):
    torch.set_num_threads(1)
    data = make_file(tmp_path / "d.hdf5")
    cfg = TrainConfig(data=str(data), out=str(tmp_path / "run"), batch_size=8, epochs=1000, fusion="none",
                      augment=False, checkpoint_every=1, max_minutes=0.002)  # 0.12 s: a step or a few
    first = Trainer(cfg)
    first.train()
    assert first.step >= 1 and first.train_seconds > 0.12
    again = Trainer(cfg)  # resumes: the budget is spent, so it trains no further
    again.train()
    assert again.step == first.step and again.train_seconds == first.train_seconds


def test_a_stop_signal_ends_the_step_with_a_checkpoint_and_the_run_resumes_there(tmp_path, capsys):
    torch.set_num_threads(1)
    data = make_file(tmp_path / "d.hdf5")
    cfg = TrainConfig(data=str(data), out=str(tmp_path / "run"), batch_size=8, lr=1e-3, warmup_steps=1, epochs=50,
                      fusion="none", augment=False, checkpoint_every=100, max_steps=8)
    trainer = Trainer(cfg)
    optimizer_step = trainer.optimizer.step

    def step_then_signal():  # SIGTERM (what `kill` sends) during the third step, inside the first epoch (5 batches)
        optimizer_step()
        if trainer.step == 2:
            os.kill(os.getpid(), signal.SIGTERM)

    trainer.optimizer.step = step_then_signal
    with pytest.raises(TrainingInterrupted, match="stopped by SIGTERM at step 3 .epoch 0. with a checkpoint"):
        trainer.train()
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL  # the handlers are given back
    resumed = Trainer(cfg)  # no epoch had ended and checkpoint_every is 100: this checkpoint is the stop's
    assert (resumed.step, resumed.epoch, resumed.epoch_step) == (3, 0, 3)
    resumed.train()
    assert resumed.step == 8
    events = tensorboard_events(tmp_path / "run")
    assert [e.step for e in events.Scalars("train/loss")] == list(range(1, 9))  # no step lost or repeated

    def interrupted(argv):
        raise TrainingInterrupted("OUT: training stopped by SIGINT at step 3")

    assert "SIGTERM: stopping after this step with a checkpoint" in capsys.readouterr().err
    assert run_main(interrupted, []) == 130  # the CLI's one line
    assert capsys.readouterr().err == "interrupted: OUT: training stopped by SIGINT at step 3\n"


def test_devices_cpu_runs_cuda_is_refused_here_and_checkpoints_load_on_any_device(tmp_path):
    torch.set_num_threads(1)
    data = make_file(tmp_path / "d.hdf5")
    cfg = dict(data=str(data), batch_size=8, warmup_steps=1, epochs=50, fusion="none", augment=False, max_steps=2)
    trainer = Trainer(TrainConfig(**cfg, out=str(tmp_path / "run"), device="cpu", precision="fp32"))
    trainer.train()
    assert trainer.device == torch.device("cpu") and trainer.step == 2
    assert all(p.device.type == "cpu" for p in trainer.ema.model.parameters())
    assert all(t.device.type == "cpu" for s in trainer.optimizer.state.values() for t in s.values())
    # training_state.pt onto an explicit map_location, the EMA policy onto a named device
    state = torch.load(tmp_path / "run" / "checkpoints" / "last" / "training_state.pt", map_location="cpu",
                       weights_only=True)
    assert state["step"] == 2
    loaded = E3FlowPolicy.from_pretrained(tmp_path / "run" / "checkpoints" / "last", device="cpu")
    assert next(loaded.parameters()).device.type == "cpu" and not loaded.training
    with pytest.raises(ValueError, match="TrainConfig.device must be 'auto', 'cpu', 'cuda' or 'cuda:N', got 'gpu'"):
        TrainConfig(device="gpu")
    with pytest.raises(ValueError, match="precision 'bf16' runs on CUDA only"):
        TrainConfig(device="cpu", precision="bf16")
    if not torch.cuda.is_available():
        with pytest.raises(UserError, match="device 'cuda': this machine has no CUDA device"):
            Trainer(TrainConfig(**cfg, out=str(tmp_path / "cuda"), device="cuda"))
        with pytest.raises(UserError, match="precision 'bf16' runs on CUDA only"):
            Trainer(TrainConfig(**cfg, out=str(tmp_path / "bf16"), device="auto", precision="bf16"))
        assert not (tmp_path / "cuda").exists() and not (tmp_path / "bf16").exists()  # refused before writing


def test_samples_are_the_same_from_memory_or_the_file_and_own_their_randomness(tmp_path):
    path = make_file(tmp_path / "d.hdf5")
    held, read = (DemoDataset(path, augment=True, sample_noise=True, in_memory=m) for m in (None, False))
    assert held.in_memory and not read.in_memory and read.demos is None  # a tiny file fits
    for i in (0, 5, len(held) - 1):  # the padded ends too
        a, b = held[i], read[i]
        assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    again = held[5]
    assert all(torch.equal(again[k], held[5][k]) for k in again)  # a sample's draws are its own, not the stream's
    held.set_epoch(1)
    assert not torch.equal(held[5]["noise"], again["noise"])  # ... and new each epoch


def test_workers_and_reading_from_the_file_train_the_same_steps(tmp_path):
    torch.set_num_threads(1)
    data = make_file(tmp_path / "d.hdf5")
    cfg = dict(data=str(data), batch_size=8, warmup_steps=1, epochs=50, fusion="none", augment=True, max_steps=6)
    Trainer(TrainConfig(**cfg, out=str(tmp_path / "plain"))).train()
    Trainer(TrainConfig(**cfg, out=str(tmp_path / "workers"), num_workers=2, in_memory=False)).train()
    np.testing.assert_allclose(step_losses(tmp_path / "workers"), step_losses(tmp_path / "plain"), rtol=1e-6)
    records = [json.loads(l) for l in (tmp_path / "workers" / "log.jsonl").read_text().splitlines()]
    assert all(0 <= r["data_wait_fraction"] <= 1 for r in records)


def lrs(run: Path) -> list[float]:
    return [e.value for e in tensorboard_events(run).Scalars("train/lr")]


def test_schedule_spans_max_steps_peaks_after_warmup_and_ends_near_zero(tmp_path):
    f = [lr_factor(k, 10, total_steps=200) for k in range(200)]
    assert f[9] == max(f) == 1.0 and f[0] == 0.1  # linear warm-up to the peak at step 10
    assert all(a >= b for a, b in zip(f[9:], f[10:])) and f[-1] < 1e-3  # then down to ~0 at the last step
    assert lr_factor(110, 10, total_steps=210) == pytest.approx(0.5)  # the cosine's middle, halfway after warm-up
    torch.set_num_threads(1)
    data = make_file(tmp_path / "d.hdf5")
    cfg = dict(data=str(data), batch_size=8, lr=1e-3, warmup_steps=2, epochs=10_000, fusion="none", augment=False,
               checkpoint_every=100, max_steps=12)
    trainer = Trainer(TrainConfig(**cfg, out=str(tmp_path / "run")))
    assert trainer.lr_at(11, 0.0) < 0.03 * 1e-3  # over max_steps, not 10,000 epochs
    trainer.train()
    got = lrs(tmp_path / "run")
    assert got == pytest.approx([1e-3 * lr_factor(k, 2, total_steps=12) for k in range(12)], rel=1e-6)
    assert np.argmax(got) == 1 and got[-1] < 0.1 * max(got)
    no_budget = Trainer(TrainConfig(**{**cfg, "max_steps": None, "epochs": 3}, out=str(tmp_path / "epochs")))
    total = 3 * no_budget.steps_per_epoch
    assert no_budget.lr_at(total - 1, 0.0) < 1e-3 * 0.03 and no_budget.lr_at(1, 0.0) == 1e-3


def test_time_budget_schedule_follows_the_training_time_and_continues_on_resume(tmp_path):
    torch.set_num_threads(1)
    data = make_file(tmp_path / "d.hdf5")
    cfg = dict(data=str(data), out=str(tmp_path / "run"), batch_size=8, lr=1e-3, warmup_steps=2, epochs=10_000,
               fusion="none", augment=False, checkpoint_every=100)
    clock = itertools.count(0, 6).__next__  # 6 s per step: a 1-minute budget is 11 steps (stops past 60 s)
    first = Trainer(TrainConfig(**cfg, max_minutes=1.0), clock=clock)
    first.train()
    assert first.step == 11 and first.train_seconds == 66
    expected = [1e-3 * lr_factor(k, 2, time_fraction=6 * k / 60) for k in range(11)]
    assert lrs(tmp_path / "run") == pytest.approx(expected, rel=1e-6, abs=1e-12)
    assert expected[-1] == pytest.approx(0, abs=1e-12) and expected[0] == 0.5e-3  # warm-up, cosine by time
    # resumed with a longer budget (72 s): the elapsed time goes on from the checkpoint's 66 s
    again = Trainer(TrainConfig(**cfg, max_minutes=1.2), clock=itertools.count(0, 6).__next__)
    assert again.train_seconds == 66
    again.train()
    assert again.step == 13
    assert lrs(tmp_path / "run")[11:] == pytest.approx([1e-3 * lr_factor(11, 2, time_fraction=66 / 72),
                                                        1e-3 * lr_factor(12, 2, time_fraction=72 / 72)], abs=1e-12)


def test_time_budget_counts_the_training_steps_not_the_epoch_ends(tmp_path, monkeypatch):
    """A validation that takes 1000 s (on a clock that ticks 1 s a reading, once per step) takes nothing from the
    budget: a method whose sampling is slow trains as long as the others."""
    torch.set_num_threads(1)
    data = make_file(tmp_path / "d.hdf5")

    class Clock:
        t = 0.0

        def __call__(self):
            self.t += 1.0
            return self.t

    clock = Clock()
    trainer = Trainer(TrainConfig(data=str(data), out=str(tmp_path / "run"), batch_size=8, epochs=10_000,
                                  fusion="none", augment=False, checkpoint_every=100, max_minutes=0.5), clock=clock)
    end_of_epoch = trainer._end_of_epoch

    def slow_end_of_epoch(*args, **kwargs):
        end_of_epoch(*args, **kwargs)
        clock.t += 1000.0

    monkeypatch.setattr(trainer, "_end_of_epoch", slow_end_of_epoch)
    trainer.train()
    assert trainer.steps_per_epoch < 10  # several slow epoch ends inside the 30 s budget
    assert trainer.step == 31 and trainer.train_seconds == 31  # stops past 30 s of steps
    lines = [json.loads(l) for l in (tmp_path / "run" / "log.jsonl").read_text().splitlines()]
    assert [l["train_seconds"] for l in lines] == [float(l["step"]) for l in lines]
    assert all(l["valid_seconds"] >= 0 for l in lines)  # valid_every = 1: each epoch's validation, timed


def test_ema_decay_follows_the_power_law_warmup(tmp_path):
    assert ema_decay_at(1) == 0.0  # the first update copies the weights
    assert ema_decay_at(11) == pytest.approx(1 - 11 ** (-2 / 3)) and ema_decay_at(1001) == pytest.approx(0.99, abs=1e-4)
    assert ema_decay_at(10 ** 9) == 0.9999 and ema_decay_at(10 ** 9, max_decay=0.99) == 0.99
    torch.set_num_threads(1)
    data = make_file(tmp_path / "d.hdf5")
    cfg = dict(data=str(data), batch_size=8, warmup_steps=1, epochs=50, fusion="none", augment=False)
    one = Trainer(TrainConfig(**cfg, out=str(tmp_path / "one"), max_steps=1))
    one.train()
    for (name, e), p in zip(one.ema.model.named_parameters(), one.policy.parameters()):
        assert torch.equal(e, p), name  # decay 0 at step 1 (a fixed 0.95 would keep 95 % of the initial weights)
    three = Trainer(TrainConfig(**cfg, out=str(tmp_path / "three"), max_steps=3))
    three.train()
    decays = [e.value for e in tensorboard_events(tmp_path / "three").Scalars("train/ema_decay")]
    assert decays == pytest.approx([ema_decay_at(k) for k in (1, 2, 3)], rel=1e-6)


def test_ema_update_moves_each_parameter_by_one_minus_decay_and_copies_buffers():
    torch.manual_seed(0)
    model = torch.nn.Sequential(torch.nn.Linear(3, 4), torch.nn.BatchNorm1d(4))
    ema = EMA(model)
    start = [p.clone() for p in ema.model.parameters()]
    with torch.no_grad():
        for p in model.parameters():
            p.add_(torch.randn_like(p))
    model.train()(torch.randn(8, 3))  # running statistics and the int64 batch counter change
    ema.update(model, 0.9)
    for e, s, p in zip(ema.model.parameters(), start, model.parameters()):
        torch.testing.assert_close(e, 0.9 * s + 0.1 * p)
    for e, b in zip(ema.model.buffers(), model.buffers()):
        assert torch.equal(e, b)
    assert int(ema.model[1].num_batches_tracked) == 1


def test_event_windows_end_at_the_last_pose_before_each_gripper_change(tmp_path):
    path = make_file(tmp_path / "d.hdf5")  # every demo closes the gripper at step 10 of 20
    for To in (1, 2):
        ds = DemoDataset(path, horizon=16, n_obs_steps=To, split="train")
        events = ds.event_windows(lead=4)
        assert len(events) == 2  # one change in each of the 2 training demos
        for i, step in events:
            grip = ds[i]["action"][To - 1:, 9]  # the executed actions, from the last observation's step on
            assert step == 3 and grip[step] == pytest.approx(0.035) and grip[step + 1] == 0.0
        assert ds.event_windows(lead=11) == []  # the change comes 10 steps in: no window sees it 11 steps ahead


def test_validation_errors_measure_position_rotation_and_gripper(tmp_path):
    ds = DemoDataset(make_file(tmp_path / "d.hdf5"), split="valid")
    batch = {k: torch.stack([ds[i][k] for i in (0, 7)]) for k in ds[0]}
    policy = E3FlowPolicy(E3FlowConfig_small())
    start, n = policy.config.n_obs_steps - 1, policy.config.n_action_steps
    truth = batch["action"][:, start: start + n]
    angle = math.radians(10)
    Rz = torch.tensor([[math.cos(angle), -math.sin(angle), 0], [math.sin(angle), math.cos(angle), 0], [0, 0, 1]])
    moved = truth.clone()
    moved[..., :3] += torch.tensor([0.003, 0.0, 0.004])  # 5 mm
    moved[..., 3:6], moved[..., 6:9] = 2 * truth[..., 3:6] @ Rz.T, truth[..., 6:9] @ Rz.T  # 10 deg, unnormalised
    moved[..., 9] += 0.002
    policy.predict_action = lambda obs, noise: {"action": moved}
    errors = validation_errors(policy, batch, torch.zeros(2, 16, 10))
    assert errors == pytest.approx({"valid_pos_mm": 5.0, "valid_rot_deg": 10.0, "valid_gripper_mm": 2.0}, rel=1e-4)
    moved[1, 2, :3] += torch.tensor([0.0, 0.012, 0.0])  # window 1's step 2 another 12 mm off: 13 mm there
    at = validation_errors(policy, batch, torch.zeros(2, 16, 10), at=torch.tensor([0, 2]), prefix="valid_event_")
    assert at["valid_event_pos_mm"] == pytest.approx((5.0 + 13.0) / 2, rel=1e-4)  # steps 0 and 2 alone
    assert at["valid_event_rot_deg"] == pytest.approx(10.0, rel=1e-4)


def test_image_effect_is_zero_for_a_policy_blind_to_its_wrist_image(tmp_path):
    from e3flow.config import E3FlowConfig

    torch.manual_seed(0)
    ds = DemoDataset(make_file(tmp_path / "d.hdf5"), split="valid")
    batch = {k: torch.stack([ds[i][k] for i in (0, 7, 12)]) for k in ds[0]}
    batch["robot0_eye_in_hand_image"][1] = 1 - batch["robot0_eye_in_hand_image"][1]  # three different images
    noise = torch.randn(3, 16, 10)
    assert image_effect(E3FlowPolicy(E3FlowConfig_small()), batch, noise) == {}  # fusion "none" reads no image
    fem = E3FlowPolicy(E3FlowConfig.preset("cpu", fusion="fem"))
    assert image_effect(fem, batch, noise)["valid_image_effect_mm"] > 0.01  # an untrained FEM policy sees it
    with torch.no_grad():
        fem.network.fusion.attn.out_proj.weight.zero_()  # the attention's output no longer depends on the image
    assert image_effect(fem, batch, noise)["valid_image_effect_mm"] == pytest.approx(0.0, abs=1e-6)


def E3FlowConfig_small():
    from e3flow.config import E3FlowConfig

    return E3FlowConfig.preset("cpu", fusion="none")


def test_best_checkpoint_is_the_callbacks_best_success_later_on_a_tie(tmp_path):
    torch.set_num_threads(1)
    data = make_file(tmp_path / "d.hdf5")  # 2 training demos: 40 windows, 2 steps per epoch
    successes, seen = iter([0.2, 0.5, 0.5, 0.1]), []

    def evaluate(policy):
        seen.append({k: v.clone() for k, v in policy.state_dict().items()})
        return {"success_rate": next(successes)}

    trainer = Trainer(TrainConfig(data=str(data), out=str(tmp_path / "run"), batch_size=20, warmup_steps=1, epochs=4,
                                  fusion="none", augment=False, eval_every=1, valid_every=0), evaluate=evaluate)
    trainer.train()
    assert len(seen) == 4 and trainer.best == 0.5
    best = E3FlowPolicy.from_pretrained(tmp_path / "run" / "checkpoints" / "best")
    for name, value in best.state_dict().items():
        torch.testing.assert_close(value, seen[2][name], msg=lambda m: f"{name}: {m}")  # the third: 0.5, later
    lines = [json.loads(l) for l in (tmp_path / "run" / "log.jsonl").read_text().splitlines()]
    assert [r["eval_success"] for r in lines] == [0.2, 0.5, 0.5, 0.1]
    assert not any("valid_pos_mm" in r for r in lines)  # valid_every 0: none


def test_one_observation_step_and_the_averaged_samples_reach_the_policy_and_the_windows(tmp_path):
    torch.set_num_threads(1)
    data = make_file(tmp_path / "d.hdf5")
    trainer = Trainer(TrainConfig(data=str(data), out=str(tmp_path / "run"), batch_size=4, fusion="none",
                                  augment=False, n_obs_steps=1, max_steps=1, n_samples=3))
    assert trainer.policy.config.n_obs_steps == 1 and trainer.policy.config.n_samples == 3
    assert trainer.valid_batch[1].shape[1] == 3  # the held-out windows' noise: one per averaged sample
    sample = trainer.train_set[0]
    assert sample["point_cloud"].shape[0] == 1 and sample["action"].shape[0] == trainer.policy.config.horizon
    trainer.train()
    saved = json.loads((tmp_path / "run" / "checkpoints" / "last" / "config.json").read_text())
    assert saved["n_obs_steps"] == 1 and saved["n_samples"] == 3
    record = json.loads((tmp_path / "run" / "log.jsonl").read_text().splitlines()[-1])
    assert math.isfinite(record["valid_pos_mm"])  # validation sampled the averaged chunks
    assert TrainConfig().n_samples == 8  # what new runs execute
    with pytest.raises(ValueError, match="n_samples"):
        TrainConfig(n_samples=0)


def test_training_seeds_are_the_runs_own_demos(tmp_path):
    data = make_file(tmp_path / "d.hdf5", n_demos=6)
    run = tmp_path / "run"
    run.mkdir()
    (run / "train_config.json").write_text(json.dumps(TrainConfig(data=str(data), n_demos=3, seed=4).to_dict()))
    names = DemoDataset.names_in(data, "train", 3, 4)
    assert len(names) == 3 and names != DemoDataset.names_in(data, "train")[:3]  # a seeded subset, not the first 3
    # make_file's demo_i has seed i
    assert training_seeds(run, 2) == [int(n.split("_")[-1]) for n in names[:2]]


def test_landmarks_and_wrist_vectors_reach_the_policy_and_bad_values_are_refused(tmp_path):
    torch.set_num_threads(1)
    data = make_file(tmp_path / "d.hdf5")
    cfg = dict(data=str(data), batch_size=8, warmup_steps=1, fusion="none", augment=False, max_steps=1, valid_every=0)
    Trainer(TrainConfig(**cfg, out=str(tmp_path / "run"), landmarks=2)).train()
    saved = E3FlowPolicy.from_pretrained(tmp_path / "run" / "checkpoints" / "last")
    assert saved.config.network.landmarks == 2 and saved.network.points.landmarks.k == 2
    assert Trainer(TrainConfig(**cfg, out=str(tmp_path / "preset"))).policy.config.network.landmarks == 8  # the cpu preset's
    assert Trainer(TrainConfig(**cfg, out=str(tmp_path / "none"), landmarks=0)).policy.network.points.landmarks is None
    with pytest.raises(ValueError, match="TrainConfig.landmarks must be >= 0"):
        TrainConfig(landmarks=-1)
    with pytest.raises(ValueError, match="architecture 'dp'"):
        TrainConfig(architecture="dp", landmarks=2)
    # the wrist image's vectors the same way (NetworkConfig.wrist_vectors), with a fusion that reads the image
    wrist = Trainer(TrainConfig(**{**cfg, "fusion": "fem"}, out=str(tmp_path / "wrist"), wrist_vectors=2)).policy
    assert wrist.config.network.wrist_vectors == 2 and wrist.network.wrist_vectors.k == 2
    assert Trainer(TrainConfig(**cfg, out=str(tmp_path / "no wrist"))).policy.network.wrist_vectors is None
    with pytest.raises(ValueError, match="TrainConfig.wrist_vectors 2 needs the wrist image"):
        TrainConfig(fusion="none", wrist_vectors=2)
    with pytest.raises(ValueError, match="TrainConfig.wrist_vectors must be >= 0"):
        TrainConfig(wrist_vectors=-1)

"""Bad input never passes silently: non-finite data, outputs and losses, changed run settings, unreadable files.

Users see one line naming the file and the problem (exit code 2), the traceback only with --debug.
"""

import dataclasses
import json
import subprocess
import sys

import h5py
import numpy as np
import pytest
import torch
from test_policy import observation, tiny_policy
from test_train import ROOT, make_file

from apps import cli
from e3flow.dataset import DemoDataset
from e3flow.errors import UserError
from e3flow.train import TrainConfig, Trainer

CFG = dict(batch_size=8, warmup_steps=1, epochs=50, fusion="none", augment=False, checkpoint_every=1)


def one_line_error(capsys, argv) -> str:
    """``e3flow ARGV`` in this process: exit code 2 and one line on stderr, which is returned."""
    assert cli.main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    return err


def train_args(data, out, *extra) -> list[str]:
    return ["train", "--task", "stack_blocks", "--data", str(data), "--out", str(out), *extra]


# ---- point 4: no NaN anywhere --------------------------------------------------------------------------------
@pytest.mark.parametrize("key", ["obs/robot0_eef_pos", "actions"])
def test_dataset_names_the_demo_and_key_of_a_nan(tmp_path, key):
    path = make_file(tmp_path / "d.hdf5")
    with h5py.File(path, "a") as f:
        f[f"data/demo_1/{key}"][4, 0] = np.nan if key == "actions" else np.inf
    with pytest.raises(ValueError, match=f"data/demo_1/{key} holds NaN or inf \\(first at step 4\\)"):
        DemoDataset(path)


def test_non_finite_loss_stops_training_without_a_checkpoint(tmp_path):
    cfg = TrainConfig(**CFG, data=str(make_file(tmp_path / "d.hdf5")), out=str(tmp_path / "run"), max_steps=2)
    Trainer(cfg).train()
    state = tmp_path / "run" / "checkpoints" / "last" / "training_state.pt"
    saved = state.read_bytes()
    trainer = Trainer(dataclasses.replace(cfg, max_steps=4))
    forward = trainer.policy.forward
    trainer.policy.forward = lambda batch: (forward(batch)[0] * float("nan"), {"loss": float("nan")})
    weights = {k: v.clone() for k, v in trainer.policy.state_dict().items()}
    with pytest.raises(UserError, match="non-finite loss \\(nan\\) at step 3"):
        trainer.train()
    assert state.read_bytes() == saved  # the checkpoint is the one before, untouched
    assert all(torch.equal(weights[k], v) for k, v in trainer.policy.state_dict().items())  # no optimizer step


def test_predict_action_names_a_non_finite_output():
    policy = tiny_policy()
    name, weight = list(policy.network.unet.named_parameters())[-1]  # the U-Net's output layer
    with torch.no_grad():
        weight.fill_(float("nan"))
    with pytest.raises(ValueError, match=f"position, rotation, gripper is NaN or inf .*'network.unet.{name}'"):
        policy.predict_action(observation())


# ---- point 5: runs keep their settings -----------------------------------------------------------------------
def test_changed_settings_are_refused_before_anything_is_written(tmp_path):
    data = make_file(tmp_path / "d.hdf5")
    run = tmp_path / "run"
    Trainer(TrainConfig(**CFG, data=str(data), out=str(run)))  # a run folder with its train_config.json
    saved = (run / "train_config.json").read_text()
    for change, match in ((dict(method="ddpm"), "method 'rectified_flow' -> 'ddpm'"),
                          (dict(preset="paper", batch_size=4), "preset 'cpu' -> 'paper', batch_size 8 -> 4")):
        with pytest.raises(UserError, match=match):
            Trainer(TrainConfig(**{**CFG, **change}, data=str(data), out=str(run)))
        assert (run / "train_config.json").read_text() == saved
    # when to stop, checkpoint and evaluate may change on resume
    Trainer(TrainConfig(**{**CFG, "checkpoint_every": 5}, data=str(data), out=str(run), max_steps=9, max_minutes=1))
    # a new run moves the old one aside
    Trainer(TrainConfig(**{**CFG, "method": "ddpm"}, data=str(data), out=str(run)), new_run=True)
    assert json.loads((run / "train_config.json").read_text())["method"] == "ddpm"
    assert json.loads((tmp_path / "run.old-1" / "train_config.json").read_text())["method"] == "rectified_flow"


def test_changed_settings_on_the_command_line_are_one_line(tmp_path, capsys):
    data = make_file(tmp_path / "d.hdf5")
    run = tmp_path / "run"
    Trainer(TrainConfig(**CFG, data=str(data), out=str(run)))
    err = one_line_error(capsys, train_args(data, run, "--method", "ddpm"))
    assert f"{run / 'train_config.json'}: the run was started with other settings" in err
    assert "method 'rectified_flow' -> 'ddpm'" in err and "--new-run" in err


@pytest.mark.parametrize("field, value", [("checkpoint_every", 0), ("batch_size", 0), ("epochs", -1),
                                          ("eval_episodes", 0), ("n_demos", 0), ("max_steps", 0), ("lr", 0.0),
                                          ("max_minutes", -1.0), ("seed", -1), ("ema_decay", 1.0),
                                          ("method", "ddpn")])
def test_train_config_refuses_bad_values(field, value):
    with pytest.raises(ValueError, match=f"TrainConfig.{field} must be"):
        TrainConfig(**{field: value})


def test_cli_refuses_zero_counts_before_work(tmp_path, capsys):
    for flag in ("--checkpoint-every", "--batch-size"):
        err = one_line_error(capsys, train_args(tmp_path / "missing.hdf5", tmp_path / "run", flag, "0"))
        assert f"TrainConfig.{flag[2:].replace('-', '_')} must be >= 1, got 0" in err
    assert not (tmp_path / "run").exists()


def test_eval_refuses_a_negative_release_settle_distance_and_no_samples(tmp_path, capsys):
    for value in ("-1", "nan"):
        err = one_line_error(capsys, ["eval", "--checkpoint", str(tmp_path / "run"), "--release-settle-mm", value])
        assert f"--release-settle-mm {float(value)}: must be a distance >= 0 (mm)" in err
    err = one_line_error(capsys, ["eval", "--checkpoint", str(tmp_path / "run"), "--n-samples", "0"])
    assert "--n-samples 0: must be at least 1" in err


def test_train_options_come_from_the_train_config_fields():
    parser = cli.build_parser()
    train = parser._subparsers._group_actions[0].choices["train"]
    options = {a.dest: a for a in train._actions}
    docs = cli.field_docs(TrainConfig)
    for f in dataclasses.fields(TrainConfig):
        assert options[f.name].help.startswith(docs[f.name].replace("%", "%%")), f.name
    args = parser.parse_args(train_args("d.hdf5", "r", "--lr", "0.01", "--betas", "0.9", "0.99", "--no-augment",
                                        "--n-demos", "3", "--max-minutes", "1.5"))
    cfg = TrainConfig(**{f.name: getattr(args, f.name) for f in dataclasses.fields(TrainConfig)})
    assert (cfg.lr, cfg.betas, cfg.augment, cfg.n_demos, cfg.max_minutes) == (0.01, (0.9, 0.99), False, 3, 1.5)
    assert cfg.epochs == TrainConfig.epochs and cfg.data == "d.hdf5"  # defaults from the dataclass


# ---- point 7: one line naming the file -----------------------------------------------------------------------
def bad_data(folder, kind: str):
    path = folder / f"{kind}.hdf5"
    if kind == "not_hdf5":
        path.write_text("not hdf5")
    elif kind == "truncated":
        make_file(path)
        path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    return path


@pytest.mark.parametrize("kind, match", [("missing", "no demonstration file at"),
                                         ("not_hdf5", "not a readable HDF5 file"),
                                         ("truncated", "not a readable HDF5 file")])
def test_bad_data_files_are_one_line_naming_the_file(tmp_path, capsys, kind, match):
    path = bad_data(tmp_path, kind)
    err = one_line_error(capsys, train_args(path, tmp_path / "run"))
    assert str(path) in err and match in err
    assert not (tmp_path / "run").exists()  # nothing written
    with pytest.raises(OSError):  # --debug: the exception itself, with its traceback
        cli.main(train_args(path, tmp_path / "run", "--debug"))


def test_bad_train_config_json_names_the_file_and_field(tmp_path, capsys):
    data = make_file(tmp_path / "d.hdf5")
    run = tmp_path / "run"
    Trainer(TrainConfig(**CFG, data=str(data), out=str(run)))
    saved = json.loads((run / "train_config.json").read_text())
    (run / "train_config.json").write_text(json.dumps({**saved, "epochs": "50"}))
    err = one_line_error(capsys, train_args(data, run))
    assert f"{run / 'train_config.json'}: TrainConfig.epochs must be int, got '50'" in err


def corrupt_checkpoint(folder, kind: str) -> None:
    weights, config = folder / "model.safetensors", folder / "config.json"
    if kind == "garbage_weights":
        weights.write_bytes(b"\x00" * 100)
    elif kind == "truncated_weights":
        weights.write_bytes(weights.read_bytes()[:500])
    elif kind == "string_horizon":
        config.write_text(json.dumps({**json.loads(config.read_text()), "horizon": "16"}))
    elif kind == "truncated_config":
        config.write_text(config.read_text()[:20])


@pytest.mark.parametrize("kind, match", [("garbage_weights", "model.safetensors: not a readable safetensors file"),
                                         ("truncated_weights", "model.safetensors: not a readable safetensors file"),
                                         ("string_horizon", "config.json: E3FlowConfig.horizon must be int, got '16'"),
                                         ("truncated_config", "config.json: Expecting")])
def test_bad_checkpoints_are_one_line_naming_the_file(tmp_path, capsys, kind, match):
    tiny_policy().save_pretrained(tmp_path / "ckpt")
    corrupt_checkpoint(tmp_path / "ckpt", kind)
    err = one_line_error(capsys, ["eval", "--checkpoint", str(tmp_path / "ckpt"), "--task", "stack_blocks"])
    assert f"{tmp_path / 'ckpt'}/{match}" in err


def test_the_e3flow_command_prints_one_line(tmp_path):
    res = subprocess.run([sys.executable, "-m", "apps", *train_args(tmp_path / "none.hdf5", tmp_path / "run")],
                         cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert res.returncode == 2 and res.stderr.strip().splitlines() == [
        f"error: no demonstration file at {tmp_path / 'none.hdf5'} (--debug for the traceback)"]

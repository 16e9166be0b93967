"""deploy/check_rig.py: the PNGs of what the policy sees; the warnings fire on a cloud with too few workspace points
and on a table plane away from the camera file's, and stay silent on the twin's own cameras."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

import deploy.check_rig as cr
from e3flow.errors import run_main
from envs.observation import WORKSPACE


@pytest.fixture(scope="module")
def frames():
    return cr.twin_frames("StackBlocks-v1", 0, None)


def warnings_of(f):
    return cr.check(f, WORKSPACE, cr.MIN_POINTS, cr.MAX_TABLE_DEG, cr.MAX_TABLE_MM)[1]


def shifted(T, dz=0.0, tilt_deg=0.0):
    """A head extrinsic moved dz up and turned tilt_deg about the base's x axis: a wrong calibration."""
    a = np.radians(tilt_deg)
    E = np.eye(4)
    E[1:3, 1:3] = [[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]
    E[2, 3] = dz
    return E @ T


def test_silent_on_the_twins_cameras_and_figures_say_why(frames):
    figures, warnings = cr.check(frames, WORKSPACE, cr.MIN_POINTS, cr.MAX_TABLE_DEG, cr.MAX_TABLE_MM)
    assert warnings == []
    assert figures["workspace_points"] > 5000 and figures["scene_points"] > 50
    assert figures["table_tilt_deg"] < 0.5 and abs(figures["table_offset_mm"]) < 5


def test_too_few_points_in_the_workspace_warns(frames):
    far = replace(frames, head_depth_mm=np.where(frames.head_depth_mm > 0, 3000, 0).astype(np.uint16))  # a wall 3 m off
    w = warnings_of(far)
    assert any(m.startswith("only 0 head points inside the workspace") for m in w), w
    empty = replace(frames, head_depth_mm=np.zeros_like(frames.head_depth_mm))
    assert any("no table found" in m for m in warnings_of(empty))


@pytest.mark.parametrize("dz, tilt, what", [(0.03, 0.0, "mm"), (0.0, 4.0, "deg")])
def test_a_table_plane_away_from_the_calibration_warns(frames, dz, tilt, what):
    w = warnings_of(replace(frames, cam_to_base=shifted(frames.cam_to_base, dz, tilt)))
    assert len(w) == 1 and w[0].startswith("the table plane seen by the head camera is"), w
    # the file's table plane moved with the same error: the cloud and the table agree again
    moved = replace(frames, cam_to_base=shifted(frames.cam_to_base, dz, tilt),
                    table_to_base=shifted(frames.table_to_base, dz, tilt))
    assert warnings_of(moved) == []


def test_the_command_writes_the_pngs_and_warns_on_a_wrong_camera_file(tmp_path, frames, capsys):
    out = tmp_path / "good"
    assert run_main(cr.main, ["--sim", "--out", str(out)]) == 0
    for name in ("cloud.png", "head.png", "wrist.png"):
        data = (out / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 2000, name
    assert json.loads((out / "check.json").read_text())["warnings"] == []
    capsys.readouterr()
    rig = tmp_path / "rig.json"
    rig.write_text(json.dumps({"head": {"serial": "1", "cam_to_base": shifted(frames.cam_to_base, 0.04).tolist()},
                               "hand": {"serial": "2"}}))
    assert run_main(cr.main, ["--sim", "--cameras", str(rig), "--out", str(tmp_path / "bad")]) == 1
    assert "warning: the table plane seen by the head camera" in capsys.readouterr().err
    assert (tmp_path / "bad" / "cloud.png").is_file()
    assert run_main(cr.main, ["--cameras", str(tmp_path / "missing.json")]) == 2
    err = capsys.readouterr().err
    assert "missing.json does not exist" in err and err.count("\n") == 1

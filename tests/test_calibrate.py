"""deploy/calibrate.py: a ChArUco board texture rendered in the twin (SAPIEN) from known arm poses; the head camera's
pose (eye-to-hand) and the wrist camera's mount (eye-in-hand) recovered within 5 mm / 0.5 deg of the twin's own
cameras; a corrupted pose set refused with nothing written; the camera file round trip through the command."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

import deploy.calibrate as cal
from deploy.cameras import load_camera_file
from e3flow.errors import run_main
from robots.piper.kinematics import PiperFK

N_VIEWS = 10
BOARD = cal.BoardSpec()


def solved(camera: str, views, K, fk):
    link = "tcp" if camera == "head" else "link6"
    pairs = [(fk.pose(link, v.q), cal.detect_board(BOARD, v.rgb, K)) for v in views]
    pairs = [(T, d) for T, d in pairs if d is not None]
    return cal.solve(camera, [T for T, _ in pairs], [d for _, d in pairs], BOARD, K)


def twin_views(camera: str):
    """N_VIEWS rendered views of ``camera``, its intrinsics and the twin's true camera pose."""
    twin = cal.TwinViews(BOARD, camera)
    out = twin.views(N_VIEWS), twin.K, twin.truth()
    twin.close()
    return out


@pytest.fixture(scope="module")
def head():
    return twin_views("head")


@pytest.fixture(scope="module")
def hand():
    return twin_views("hand")


@pytest.fixture(scope="module")
def fk():
    return PiperFK()


def test_the_head_camera_pose_is_recovered_from_a_board_on_the_gripper(head, fk):
    views, K, truth = head
    from envs.twin import HEAD_EYE

    assert len(views) == N_VIEWS
    assert np.allclose(truth[:3, 3], HEAD_EYE, atol=1e-4)  # the truth is the twin's head camera, not the solver's
    sol = solved("head", views, K, fk)
    mm, deg = cal.pose_error(sol.X, truth)
    assert mm < 5.0 and deg < 0.5, (mm, deg)
    assert cal.check(sol, cal.MAX_PX, cal.MAX_MM, cal.MAX_DEG) is None
    assert sol.residuals.px < 1.0 and len(sol.residuals.per_view) == sol.views >= cal.MIN_VIEWS


def test_the_wrist_camera_mount_is_recovered_and_matches_the_urdf(hand, fk):
    views, K, truth = hand
    sol = solved("hand", views, K, fk)
    for reference in (truth, cal.urdf_wrist_camera(fk)):  # the twin's mounted camera, and the URDF's value
        mm, deg = cal.pose_error(sol.X, reference)
        assert mm < 5.0 and deg < 0.5, (mm, deg)
    table = cal.table_from_board(sol.Y, thickness=0.0005)  # the twin's board lies 0.5 mm above the table top
    assert abs(table[2, 3]) < 0.002 and cal.rotation_deg(table[:3, :3]) < 0.5


def test_a_corrupted_pose_set_is_refused_and_nothing_is_written(head, fk, tmp_path, capsys):
    views, K, _ = head
    wrong = [cal.View(views[(k + 1) % len(views)].q, v.rgb) for k, v in enumerate(views)]  # joints of other views
    sol = solved("head", wrong, K, fk)
    reason = cal.check(sol, cal.MAX_PX, cal.MAX_MM, cal.MAX_DEG)
    assert reason is not None and reason.startswith("refused: head camera")
    cal.save_views(tmp_path / "views", "head", wrong, K, np.zeros(5))
    out = tmp_path / "rig.json"
    assert run_main(cal.main, ["--camera", "head", "--views", str(tmp_path / "views"), "--out", str(out)]) == 1
    assert not out.exists()
    assert "refused: head camera" in capsys.readouterr().err
    # one joint off by 0.05 rad in three views (a stale or misread joint feedback) is refused too
    bent = [cal.View(v.q + (np.r_[0, 0.05, 0, 0, 0, 0] if k % 3 == 0 else 0), v.rgb) for k, v in enumerate(views)]
    assert cal.check(solved("head", bent, K, fk), cal.MAX_PX, cal.MAX_MM, cal.MAX_DEG) is not None


def test_the_command_writes_a_camera_file_and_never_overwrites_it_silently(head, hand, tmp_path, capsys):
    (views, K, truth), (hviews, hK, htruth) = head, hand
    cal.save_views(tmp_path / "head", "head", views, K, np.zeros(5))
    cal.save_views(tmp_path / "hand", "hand", hviews, hK, np.zeros(5))
    out = tmp_path / "rig.json"
    assert run_main(cal.main, ["--camera", "hand", "--views", str(tmp_path / "hand"), "--out", str(out)]) == 2
    assert "calibrate it first" in capsys.readouterr().err and not out.exists()
    assert run_main(cal.main, ["--camera", "head", "--views", str(tmp_path / "head"), "--out", str(out),
                               "--head-serial", "111", "--hand-serial", "222"]) == 0
    cfg = load_camera_file(out)
    mm, deg = cal.pose_error(cfg["head"]["cam_to_base"], truth)
    assert mm < 5.0 and deg < 0.5 and cfg["head"]["serial"] == "111"
    before = out.read_text()
    assert run_main(cal.main, ["--camera", "head", "--views", str(tmp_path / "head"), "--out", str(out)]) == 2
    assert "exists: pass --update" in capsys.readouterr().err and out.read_text() == before
    assert run_main(cal.main, ["--camera", "hand", "--views", str(tmp_path / "hand"), "--out", str(out),
                               "--update", "--board-thickness", "0.0005"]) == 0
    cfg = load_camera_file(out)
    assert np.allclose(cfg["head"]["cam_to_base"], json.loads(before)["head"]["cam_to_base"])  # kept
    assert cal.pose_error(cfg["hand"]["cam_to_flange"], htruth)[0] < 5.0 and cfg["hand"]["serial"] == "222"
    assert abs(cfg["table_to_base"][2, 3]) < 0.002
    assert set(json.loads(out.read_text())["calibration"]) == {"head", "hand"}


def test_bad_input_is_one_line_naming_it(tmp_path, capsys):
    with pytest.raises(ValueError, match="--board '5x7:0.04'"):
        cal.BoardSpec.parse("5x7:0.04")
    with pytest.raises(ValueError, match="DICT_NOPE"):
        cal.BoardSpec.parse("5x7:0.04:0.03:DICT_NOPE")
    (tmp_path / "v").mkdir()
    np.savez(tmp_path / "v" / "view_000.npz", camera="head", q=np.zeros(6))
    assert run_main(cal.main, ["--camera", "head", "--views", str(tmp_path / "v"), "--out", str(tmp_path / "r.json")]) == 2
    err = capsys.readouterr().err
    assert "view_000.npz: missing key(s) ['K', 'dist', 'rgb']" in err and err.count("\n") == 1
    board = tmp_path / "board.png"
    assert run_main(cal.main, ["--print-board", str(board), "--dpi", "100"]) == 0
    import cv2

    img = cv2.imread(str(board), cv2.IMREAD_GRAYSCALE)
    assert img.shape == (round(0.29 * 100 / 0.0254), round(0.21 * 100 / 0.0254))  # A4-sized board with 5 mm margins
    shutil.rmtree(tmp_path / "v")

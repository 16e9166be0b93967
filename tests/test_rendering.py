"""SAPIEN renders real frames through the driver the setup installed, and the first frame is fast."""

import json
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np

from envs.rendering import compute_brdf_lut

ROOT = Path(__file__).resolve().parents[1]

# A box 1 m in front of a camera; prints the first-frame time and saves colour and position images.
SCENE = textwrap.dedent("""
    import json, sys, time
    import numpy as np
    from envs.rendering import ensure_vulkan_driver, install_brdf_lut, brdf_lut
    ensure_vulkan_driver()
    import sapien
    use_lut, out = sys.argv[1] == "ours", sys.argv[2]
    if use_lut:
        brdf_lut()  # cached on disk by the setup; not part of the frame
    t0 = time.perf_counter()
    scene = sapien.Scene()
    scene.set_ambient_light([0.3, 0.3, 0.3])
    scene.add_directional_light([0.3, 1, -1], [1, 1, 1])
    for i, rough in enumerate([0.1, 0.5, 0.9]):
        mat = sapien.render.RenderMaterial(base_color=[0.8, 0.2 + 0.3 * i, 0.2, 1], roughness=rough, metallic=0.5)
        b = scene.create_actor_builder()
        b.add_box_visual(half_size=[0.1, 0.1, 0.1], material=mat)
        b.build_kinematic().set_pose(sapien.Pose([1.0, -0.3 + 0.3 * i, 0]))
    cam = scene.add_camera("cam", 96, 96, 1.0, 0.01, 10.0)
    if use_lut:
        install_brdf_lut(cam)
    scene.update_render()
    cam.take_picture()
    rgb = cam.get_picture("Color")
    pos = cam.get_picture("Position")
    dt = time.perf_counter() - t0
    np.savez(out, rgb=rgb, pos=pos)
    print(json.dumps({"first_frame_s": dt}))
""")


def render_in_fresh_process(mode: str, out: Path) -> tuple[float, np.ndarray, np.ndarray]:
    res = subprocess.run([sys.executable, "-c", SCENE, mode, str(out)], cwd=ROOT, capture_output=True,
                         text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-2000:]
    seconds = json.loads(res.stdout.strip().splitlines()[-1])["first_frame_s"]
    data = np.load(out)
    return seconds, data["rgb"], data["pos"]


def test_real_frame_fast_and_identical_to_sapiens_own_path(tmp_path):
    fast, rgb, pos = render_in_fresh_process("ours", tmp_path / "ours.npz")
    slow, rgb_ref, _ = render_in_fresh_process("sapien", tmp_path / "sapien.npz")
    print(f"first frame: {fast:.3f} s with the precomputed BRDF table, {slow:.3f} s with SAPIEN's own")

    # A real picture: three differently coloured boxes in front of the background, not a constant image.
    assert rgb.shape == (96, 96, 4) and np.isfinite(rgb).all()
    assert rgb[..., :3].std() > 0.05
    # Valid depth: the camera looks along +x, OpenGL-style camera frame (z backwards). The boxes' front
    # faces are at x = 0.9 m, so depth there is 0.9; background pixels have no geometry (position w = 1).
    depth = -pos[..., 2]
    hit = pos[..., 3] < 1
    assert 0.1 < hit.mean() < 0.9
    np.testing.assert_allclose(depth[hit].min(), 0.9, atol=2e-3)
    assert (depth[hit] < 1.2).all()
    colours = np.unique((rgb[..., :3][hit] * 255).astype(np.uint8), axis=0)
    assert len(colours) >= 3 and np.abs(rgb[hit][:, :3].mean(0) - rgb[~hit][:, :3].mean(0)).max() > 0.05
    # Same pixels as SAPIEN's own BRDF table (scenes without an environment map, like the twin's).
    np.testing.assert_array_equal(rgb, rgb_ref)
    assert fast < 5.0, f"first frame took {fast:.1f} s"


def test_brdf_lut_is_the_split_sum_table():
    lut = compute_brdf_lut(size=16, samples=256)
    assert lut.shape == (16, 16, 4) and lut.dtype == np.float32
    scale, bias = lut[..., 0], lut[..., 1]
    # Rows are n.v, columns roughness. Known limits of the split-sum integral: at grazing-free, smooth
    # incidence (n.v -> 1, roughness -> 0) scale + bias -> 1; everything lies in [0, 1]; rougher is darker.
    assert abs(scale[-1, 0] + bias[-1, 0] - 1.0) < 0.03
    assert (scale >= 0).all() and (bias >= 0).all() and (scale + bias <= 1.0 + 1e-6).all()
    assert (np.diff(scale[-1] + bias[-1]) <= 1e-6).all()

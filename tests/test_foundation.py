"""The package imports and every entry point answers --help from the repository root."""

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, *args], cwd=ROOT, capture_output=True, text=True, timeout=120)


def test_packages_import():
    import apps.cli  # noqa: F401
    import contract.actions  # noqa: F401
    import deploy  # noqa: F401
    import e3flow
    import robots.piper

    assert e3flow.__version__ == "0.1.0"
    assert robots.piper.PIPER_DIR.is_dir()


def test_version_and_help_list_the_entry_points():
    from apps.cli import COMMANDS

    res = run("-m", "apps", "--version")
    assert res.returncode == 0 and res.stdout.strip() == "e3flow 0.1.0"
    res = run("-m", "apps", "--help")
    assert res.returncode == 0
    for name in COMMANDS:
        assert name in res.stdout


@pytest.mark.parametrize("script, flags", [
    ("envs/collect.py", ["--task", "--num-demos", "--out", "--seed", "--workers", "--tilt-deg"]),
    ("deploy/run_piper.py", ["--checkpoint", "--can", "--sim", "--dry-run"]),
])
def test_scripts_help(script, flags):
    res = run(script, "--help")
    assert res.returncode == 0, res.stderr
    for flag in flags:
        assert flag in res.stdout


def test_collect_rejects_bad_input_before_work(tmp_path):
    res = run("envs/collect.py", "--task", "stack_blockz", "--num-demos", "2", "--out", str(tmp_path / "x.hdf5"))
    assert res.returncode == 2 and "invalid choice: 'stack_blockz'" in res.stderr
    blocked = tmp_path / "file"
    blocked.write_text("")  # a file where a folder is needed
    res = run("envs/collect.py", "--task", "stack_blocks", "--num-demos", "2", "--out", str(blocked / "x.hdf5"))
    assert res.returncode != 0 and "cannot create folder" in res.stderr

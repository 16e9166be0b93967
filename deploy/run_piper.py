"""Run a trained E3Flow policy on the AgileX PIPER, or on its twin through the same code path.

    python deploy/run_piper.py --checkpoint runs/stack_blocks --can can0          # the real arm
    python deploy/run_piper.py --checkpoint runs/stack_blocks --sim StackBlocks-v1
    python deploy/run_piper.py --checkpoint runs/stack_blocks --dry-run           # virtual CAN bus, simulated arm

All three run deploy/loop.py: policy chunk -> IK -> ruckig at 200 Hz -> safety layer -> backend, parking
before the motors are disabled. ``--sim`` drives the twin's joints (sim time) and reports success;
``--dry-run`` drives piper_sdk over python-can's virtual bus, where deploy/sim_arm.py answers like the arm
(real time), with the twin rendering the cameras at the simulated arm's joints. The real arm needs
``--cameras FILE`` (RealSense serials and the head camera's extrinsic, see deploy/cameras.py).

``--record FILE`` adds the episode to FILE (deploy/record.py's RolloutRecorder: per chunk the observation, the
chunk and its IK statuses, refused chunks marked; per step the commanded and measured joints) in the layout of
envs/collect.py, written atomically after the arm is parked; an existing FILE keeps its episodes.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run as a script from anywhere

import gymnasium as gym  # noqa: E402  (after the path)
import numpy as np  # noqa: E402
import torch  # noqa: E402

import envs  # noqa: E402,F401  (Vulkan driver, registrations)
from contract.observation import to_policy_obs  # noqa: E402
from deploy.backends import PiperSDKBackend, TwinBackend  # noqa: E402
from deploy.cameras import RealSenseRig  # noqa: E402
from deploy.loop import DeployLoop, SimClock, WallClock  # noqa: E402
from deploy.record import RolloutRecorder  # noqa: E402
from e3flow.demo_file import EpisodeParts, check_output_path, output_lock  # noqa: E402
from e3flow.devices import DEVICE_HELP, resolve_device  # noqa: E402
from e3flow.errors import add_debug_argument, run_main  # noqa: E402
from e3flow.policy import E3FlowPolicy  # noqa: E402
from e3flow.train import checkpoint_folder  # noqa: E402
from envs.observation import policy_observation  # noqa: E402
from robots.piper import READY_QPOS  # noqa: E402
from robots.piper.kinematics import PiperIK  # noqa: E402


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", required=True, type=Path, help="run folder with config.json + model.safetensors")
    p.add_argument("--can", default="can0", help="SocketCAN interface of the arm (default: %(default)s)")
    mode = p.add_mutually_exclusive_group()
    mode.add_argument("--sim", metavar="TASK", help="drive the ManiSkill twin of TASK (an env id) instead of the arm")
    mode.add_argument("--dry-run", action="store_true", help="python-can virtual bus with a simulated arm")
    p.add_argument("--task", default="StackBlocks-v1", help="twin scene for --dry-run's cameras (default: %(default)s)")
    p.add_argument("--cameras", type=Path, help="camera config JSON for the real rig (deploy/cameras.py)")
    p.add_argument("--max-steps", type=int, default=300, help="policy steps (10 Hz) per episode")
    p.add_argument("--seed", type=int, default=100000, help="twin episode seed (default: %(default)s)")
    p.add_argument("--device", default="auto", help=DEVICE_HELP)
    p.add_argument("--yes", action="store_true", help="move the real arm without asking for confirmation first")
    p.add_argument("--record", type=Path, metavar="FILE",
                   help="add the episode (observations, chunks, executed joints, refused chunks) to FILE (.hdf5)")
    add_debug_argument(p)
    return p


def twin_observer(env, sync_to=None):
    """The policy observation from the twin; with ``sync_to`` (a backend) the twin's robot is first set to that
    arm's measured joints, so its cameras see the arm where it is."""
    u = env.unwrapped

    def observe():
        if sync_to is not None:
            s = sync_to.state()
            u.agent.robot.set_qpos(torch.tensor([[*s.q, s.finger, s.finger]], dtype=torch.float32))
        return to_policy_obs(u.get_obs())

    return observe


def rig_observer(rig: RealSenseRig, backend):
    """The policy observation from the real rig: its cameras and the arm's measured joints (the tcp pose by FK),
    through the twin's observation function."""
    ik = PiperIK()

    def observe():
        rgb, depth, hand = rig.frames()
        s = backend.state()
        obs = policy_observation(head_rgb=rgb, head_depth_mm=depth, K=rig.K, cam_to_world=rig.cfg["head"]["cam_to_base"],
                                 hand_rgb=hand, tcp_pose=ik.forward(s.q), gripper_qpos=np.array([s.finger, s.finger]),
                                 table_pose=rig.cfg.get("table_to_base"))  # as deploy/record.py records demos
        return to_policy_obs({k: torch.from_numpy(v)[None] for k, v in obs.items()})

    return observe


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.record is None:
        return run(args)
    check_output_path(args.record)
    with output_lock(args.record):
        return run(args)


def run(args) -> int:
    folder = checkpoint_folder(args.checkpoint)
    torch.set_num_threads(1)
    policy = E3FlowPolicy.from_pretrained(folder, device=resolve_device(args.device))
    n_obs = policy.config.n_obs_steps
    arm, recorder = None, None if args.record is None else RolloutRecorder()
    if args.sim:
        env = gym.make(args.sim, action_mode="joint")
        env.reset(seed=args.seed)
        backend = TwinBackend(env)
        u = env.unwrapped
        loop = DeployLoop(policy, backend, twin_observer(env), clock=SimClock(backend), n_obs_steps=n_obs,
                          base_from_world=np.linalg.inv(u.base_pose.to_transformation_matrix()),
                          is_success=lambda: bool(u.evaluate()["success"][0]), recorder=recorder)
    elif args.dry_run:
        from deploy.sim_arm import SimulatedPiper  # needs python-can, of the optional hardware extra

        channel = "piper_dry_run"
        arm = SimulatedPiper(channel, READY_QPOS)
        env = gym.make(args.task)
        env.reset(seed=args.seed)
        backend = PiperSDKBackend(channel, virtual=True)
        loop = DeployLoop(policy, backend, twin_observer(env, sync_to=backend), clock=WallClock(), n_obs_steps=n_obs,
                          recorder=recorder)
    else:
        if args.cameras is None:
            raise SystemExit("the real arm needs --cameras FILE (serials and the head camera's extrinsic)")
        confirm_real_arm(args)
        backend = PiperSDKBackend(args.can)
        rig = RealSenseRig.from_file(args.cameras)
        loop = DeployLoop(policy, backend, rig_observer(rig, backend), clock=WallClock(), n_obs_steps=n_obs,
                          recorder=recorder)
    try:
        result = loop.run(args.max_steps)
    finally:
        if arm is not None:
            arm.close()
    summary = {"mode": "sim" if args.sim else "dry-run" if args.dry_run else "piper", "steps": result.steps,
               "chunks": result.chunks, "refused_chunks": len(result.refused_chunks), "success": result.success,
               "parked": result.parked, "stopped_by": result.stopped_by,
               "inference_ms_median": float(np.median(result.inference_ms)) if result.inference_ms else None}
    if result.refused_chunks:
        summary["first_refusal"] = result.refused_chunks[0]
    if recorder is not None:
        summary["recorded"] = save_rollout(args, folder, recorder, summary)
    print(json.dumps(summary))
    if result.chunks and len(result.refused_chunks) == result.chunks:
        print(f"every chunk was refused ({result.chunks} of {result.chunks}): the policy's poses are out of reach, "
              f"first: {result.refused_chunks[0][1]}", file=sys.stderr)
        return 1
    return 0 if result.parked and not result.stopped_by else 1


def save_rollout(args, folder: Path, recorder: RolloutRecorder, summary: dict) -> int:
    """Add the episode to args.record (its earlier episodes first); returns how many the file holds."""
    parts = EpisodeParts(args.record, {"kind": "policy rollouts"})
    if args.record.exists():
        parts.adopt(args.record)
    if len(recorder):
        attrs = {k: v for k, v in summary.items() if k in ("mode", "steps", "chunks", "refused_chunks", "success",
                                                              "parked", "stopped_by")}
        parts.save({**attrs, "checkpoint": str(folder), "seed": args.seed}, **recorder.arrays())
    mode = summary["mode"]
    meta = {"env_name": args.sim or args.task, "type": "piper_rollout", "real": mode == "piper", "mode": mode,
            "rig_file": None if args.cameras is None or mode != "piper" else str(args.cameras.resolve()),
            "samples": "one per chunk: obs/* the observation it was predicted from, actions its first pose; "
                       "rollout/* the chunks, IK statuses, refusals and the executed joints (deploy/record.py)",
            "env_kwargs": {"control_freq": 10, "robot": "piper",
                           "action": "10-D absolute tcp pose: position, rotation column 1, column 2, finger opening (m)"}}
    return parts.write(meta)


def confirm_real_arm(args) -> None:
    """The real arm moves only after the user says so (or passed --yes)."""
    if args.yes:
        return
    prompt = f"This moves the real PIPER on {args.can}. Keep clear of it and a hand on the e-stop. Type 'yes': "
    if not sys.stdin.isatty():
        raise SystemExit("refusing to move the real arm without confirmation: run in a terminal or pass --yes")
    if input(prompt).strip().lower() != "yes":
        raise SystemExit("not confirmed: the arm was not touched")


if __name__ == "__main__":
    sys.exit(run_main(main))

"""envs/evaluate.py: per-episode diagnostics (IK failures, held steps, task stage), the Wilson interval, McNemar's
exact test, the worker processes (the same results as one process), and envs/seeds.py."""

import json
import math
import time
from types import SimpleNamespace

import gymnasium as gym
import pytest
import torch
from mani_skill.utils.structs.pose import Pose
from scipy import stats  # e3nn's dependency

from contract.rotations import quat_xyzw_to_matrix
from envs.evaluate import EVAL_SEED, SETTLE_STEPS, GripperChanges, evaluate, mcnemar_exact_p, wilson_interval
from envs.seeds import COLLECT_SEED, VALID_SEED, check_disjoint
from robots.piper import FINGER_OPEN, FINGER_SQUEEZE


RELEASE = (FINGER_SQUEEZE, FINGER_SQUEEZE, FINGER_OPEN)  # closed for two chunks, then open


class PoseStandIn:
    """A cheap policy: every action is the TCP pose of the last observation (``offset`` m added), the fingers at
    ``fingers[i]`` in chunk i (the last one from then on). An offset of a metre or more is out of the arm's reach:
    every such pose fails its IK and is held."""

    def __init__(self, offset=(0.0, 0.0, 0.0), n_obs_steps=2, n_action_steps=4, turn_deg=0.0, fingers=(FINGER_OPEN,)):
        self.config = SimpleNamespace(n_obs_steps=n_obs_steps, n_action_steps=n_action_steps)
        self.offset = torch.tensor(offset)
        c, s = math.cos(math.radians(turn_deg)), math.sin(math.radians(turn_deg))
        self.turn = torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])  # about the tool's z (J6's axis)
        self.resets = 0
        self.fingers, self.chunks = fingers, 0

    def eval(self):
        return self

    def reset(self):
        self.resets += 1

    def predict_action(self, obs):
        p = obs["robot0_eef_pos"][0, -1].float() + self.offset
        R = quat_xyzw_to_matrix(obs["robot0_eef_quat"][0, -1].float()) @ self.turn
        fingers = self.fingers[min(self.chunks, len(self.fingers) - 1)]
        self.chunks += 1
        a = torch.cat([p, R[:, 0], R[:, 1], torch.tensor([fingers])])
        return {"action": a.expand(1, self.config.n_action_steps, 10).clone(), "timing": {"total_ms": 0.0}}


def test_wilson_interval():
    lo, hi = wilson_interval(5, 10)
    assert lo == pytest.approx(0.2366, abs=1e-4) and hi == pytest.approx(0.7634, abs=1e-4)
    assert wilson_interval(0, 10)[0] == 0.0 and wilson_interval(10, 10)[1] == 1.0
    assert 0.0 < wilson_interval(0, 10)[1] < 0.3  # no successes in 10 is no proof of a 0% policy
    assert wilson_interval(0, 0) == [0.0, 1.0]


@pytest.mark.parametrize("only_a,only_b", [(43, 27), (1, 8), (8, 1), (0, 5), (30, 17), (250, 260)])
def test_mcnemar_exact_p_is_scipys_two_sided_binomial_test(only_a, only_b):
    expected = stats.binomtest(only_a, only_a + only_b, 0.5).pvalue
    assert mcnemar_exact_p(only_a, only_b) == pytest.approx(expected, rel=1e-12)
    assert mcnemar_exact_p(only_a, only_b) == mcnemar_exact_p(only_b, only_a)


def test_mcnemar_exact_p_edges():
    assert mcnemar_exact_p(0, 0) == 1.0 and mcnemar_exact_p(3, 3) == 1.0  # no evidence either way
    assert mcnemar_exact_p(10, 0) == 2 / 2 ** 10  # ten of ten discordant pairs one way


def test_seed_sets():
    assert COLLECT_SEED == 0 and EVAL_SEED == 100_000 and VALID_SEED == 200_000
    check_disjoint(range(0, 1000), range(VALID_SEED, VALID_SEED + 20), range(EVAL_SEED, EVAL_SEED + 50))
    with pytest.raises(ValueError, match="collection and evaluation"):
        check_disjoint(range(0, EVAL_SEED + 1), [VALID_SEED], range(EVAL_SEED, EVAL_SEED + 50))
    with pytest.raises(ValueError, match="validation and evaluation") as e:
        check_disjoint([1, 2], {7, 8}, range(8, 10))
    assert "collection" not in str(e.value)
    check_disjoint(range(0, 10**12), [], [])  # ranges are compared by their bounds, never expanded


def test_stage_from_privileged_state():
    env = gym.make("StackBlocks-v1", obs_mode="state_dict")
    try:
        env.reset(seed=EVAL_SEED)
        twin = env.unwrapped
        start = twin.stage_start()
        assert twin.STAGES == ("none", "reached", "grasped", "lifted", "placed")
        assert twin.STAGES[twin.stage(start)] == "none"  # the arm starts far above the blocks
        green = twin.blocks[1]
        p, q = green.pose.p.clone(), green.pose.q.clone()
        near = twin.agent.tcp_pose.p.clone()
        near[0, 2] -= 0.02  # just under the fingertips: reached, and far above its start
        green.set_pose(Pose.create_from_pq(near, q))
        assert twin.stage(start) >= twin.STAGES.index("reached")
        above = p.clone()
        above[0, 2] += 0.05
        green.set_pose(Pose.create_from_pq(above, q))
        assert twin.STAGES[twin.stage(start)] == "lifted"
        above[0, 2] = p[0, 2] + 0.01  # 1 cm is not lifted
        green.set_pose(Pose.create_from_pq(above, q))
        assert twin.STAGES[twin.stage(start)] == "none"
        red = twin.blocks[0]  # the green block on the red one, on the table, at rest: placed
        table = [0.3, 0.0, twin.BLOCK / 2]
        red.set_pose(Pose.create_from_pq(torch.tensor([table]), torch.tensor([[1.0, 0, 0, 0]])))
        green.set_pose(Pose.create_from_pq(torch.tensor([[0.3, 0.0, 1.5 * twin.BLOCK]]), torch.tensor([[1.0, 0, 0, 0]])))
        assert twin.STAGES[twin.stage(start)] == "placed"
        info = twin.evaluate()  # the measurements behind the check, recorded at each episode's end
        assert bool(info["red_on_table"][0]) and float(info["green_offset_mm"][0]) == pytest.approx(0.0, abs=0.5)
        assert float(info["green_above_mm"][0]) == pytest.approx(0.0, abs=0.5)
        green.set_pose(Pose.create_from_pq(torch.tensor([[0.3, 0.03, 1.5 * twin.BLOCK]]), torch.tensor([[1.0, 0, 0, 0]])))
        info = twin.evaluate()  # 30 mm beside the red block: more than 0.6 edges (21 mm) off, not stacked
        assert not bool(info["stacked"][0]) and float(info["green_offset_mm"][0]) == pytest.approx(30.0, abs=0.5)
        assert float(info["green_dy_mm"][0]) == pytest.approx(30.0, abs=0.5)  # to the robot's left
        assert float(info["green_dx_mm"][0]) == pytest.approx(0.0, abs=0.5)
        red.set_pose(Pose.create_from_pq(torch.tensor([[0.3, 0.0, twin.BLOCK]]), torch.tensor([[1.0, 0, 0, 0]])))
        assert not bool(twin.evaluate()["red_on_table"][0])  # 17.5 mm above its resting height
    finally:
        env.close()
    for env_id, extra in (("StoringToys-v1", "in_bowl"), ("BottlePlace-v1", "upright"), ("Assembly-v1", "inserted_one")):
        env = gym.make(env_id, obs_mode="state_dict")
        try:
            env.reset(seed=EVAL_SEED)
            twin = env.unwrapped
            assert twin.STAGES[-2:] == (extra, "placed") and twin.STAGES[twin.stage(twin.stage_start())] == "none"
        finally:
            env.close()


def test_evaluate_records_ik_failures_held_steps_and_stages(tmp_path):
    steps = 8
    held = evaluate(PoseStandIn(offset=(2.0, 0.0, 0.0)), "StackBlocks-v1", 2, tmp_path / "far", record=1,
                    max_steps=steps)
    for r in held["episodes_detail"]:  # every pose 2 m away: an IK failure, and held, at every step
        assert (r["steps"], r["ik_failures"], r["steps_held"], r["stage"]) == (steps, steps, steps, "none")
    assert held["mean_ik_failures"] == held["mean_steps_held"] == steps
    assert held["stages"] == {"none": 2, "reached": 0, "grasped": 0, "lifted": 0, "placed": 0}
    assert held["success_rate"] == 0.0 and held["success_ci95"] == wilson_interval(0, 2)
    assert (tmp_path / "far" / "episode_000.mp4").is_file() and not (tmp_path / "far" / "episode_001.mp4").exists()
    on_disk = json.loads((tmp_path / "far" / "summary.json").read_text())
    assert on_disk["stages"] == held["stages"] and on_disk["episodes_detail"][1]["seed"] == EVAL_SEED + 1

    policy = PoseStandIn()  # the current pose: reachable, executed
    still = evaluate(policy, "StackBlocks-v1", 1, None, record=0, max_steps=steps)
    (r,) = still["episodes_detail"]
    assert r["ik_failures"] == r["steps_held"] == 0 and r["stage"] == "none" and policy.resets == 1
    # the task's check at the end: the red block still on the slope, the green one beside it, not held
    assert r["final"]["red_on_table"] == 0.0 and r["final"]["released"] == 1.0
    assert 80 < r["final"]["green_offset_mm"] < 100  # the blocks rest 9 cm apart against the slope's stop
    for key in ("success_rate", "mean_episode_length", "latency_ms_per_chunk", "episodes_detail"):
        assert key in still
    assert still["mean_episode_length"] == steps and still["latency_ms_per_chunk"] == 0.0
    assert r["release_distance_mm"] == []  # the fingers were never closed


def test_releases_record_the_arms_distance_and_can_wait_for_it():
    steps = 8
    # closed for two chunks, then opened at the start of the third, 1 cm from where the arm is then: one release
    (r,) = evaluate(PoseStandIn(offset=(0.0, 0.0, 0.01), fingers=RELEASE), "StackBlocks-v1", 1, None, record=0,
                    max_steps=steps + 4)["episodes_detail"]
    assert r["release_distance_mm"] == [10.0] and r["steps_settling"] == 0

    # the same with the release waiting for the arm: it opens once the TCP is within 3 mm of the pose (the pose is
    # 1 cm above where the arm was, so it waits a step or more); within 0 mm never holds: it waits its 10 steps
    (r,) = evaluate(PoseStandIn(offset=(0.0, 0.0, 0.01), fingers=RELEASE), "StackBlocks-v1", 1, None, record=0,
                    max_steps=steps + 4 + SETTLE_STEPS, release_settle_mm=3.0)["episodes_detail"]
    assert 1 <= r["steps_settling"] < SETTLE_STEPS and len(r["release_distance_mm"]) == 1
    assert r["release_distance_mm"][0] <= 3.0
    waited = evaluate(PoseStandIn(offset=(0.0, 0.0, 0.01), fingers=RELEASE), "StackBlocks-v1", 1, None, record=0,
                      max_steps=steps + 4 + SETTLE_STEPS, release_settle_mm=0.0)
    (r,) = waited["episodes_detail"]
    assert r["steps_settling"] == SETTLE_STEPS and waited["release_settle_mm"] == 0.0
    assert len(r["release_distance_mm"]) == 1 and r["release_distance_mm"][0] < 10.0
    # grasps are not held back, even within 0 mm
    (r,) = evaluate(PoseStandIn(offset=(0.0, 0.0, 0.01), fingers=(FINGER_OPEN, FINGER_SQUEEZE)), "StackBlocks-v1", 1,
                    None, record=0, max_steps=steps, release_settle_mm=0.0)["episodes_detail"]
    assert r["steps_settling"] == 0 and r["release_distance_mm"] == []
    for bad in (-1.0, float("nan")):
        with pytest.raises(ValueError, match=f"release_settle_mm {bad}: must be a distance >= 0"):
            GripperChanges(bad)


def test_evaluate_counts_misses_at_a_joint_limit():
    """A policy that keeps turning the wrist (the arm trails it: J6 reaches its +120 deg limit after ~36 steps), and
    the poses past the limit are projected there (10 deg off, inside the 20 deg bound): counted as at a joint limit, J6 named."""
    (r,) = evaluate(PoseStandIn(turn_deg=10.0, n_action_steps=1), "StackBlocks-v1", 1, None, record=0, max_steps=60)["episodes_detail"]
    assert r["steps_at_joint_limit"] >= 10 and set(r["joints_at_limit"]) == {"J6"}
    assert r["steps_at_joint_limit"] <= r["ik_failures"]
    (still,) = evaluate(PoseStandIn(), "StackBlocks-v1", 1, None, record=0, max_steps=8)["episodes_detail"]
    assert still["steps_at_joint_limit"] == 0 and still["joints_at_limit"] == {}


def test_workers_give_the_results_of_one_process(tmp_path):
    from e3flow import E3FlowConfig, E3FlowPolicy

    torch.manual_seed(0)
    policy = E3FlowPolicy(E3FlowConfig.preset("cpu"))
    n = policy.normalizer  # fitted-looking statistics about the scene, so the actions land near the blocks
    n.pos_scale.fill_(0.08)
    policy.save_pretrained(tmp_path / "ckpt")
    kw = dict(env_id="StackBlocks-v1", episodes=2, seed=EVAL_SEED + 2, record=1, max_steps=16, checkpoint=tmp_path / "ckpt",
              execution={"n_action_steps": 4})  # each worker applies it to the policy it loads
    t0 = time.monotonic()
    one = evaluate(None, out_dir=tmp_path / "one", **kw)
    t1 = time.monotonic()
    two = evaluate(None, out_dir=tmp_path / "two", workers=2, **kw)
    print(f"1 process {t1 - t0:.1f} s, 2 workers {time.monotonic() - t1:.1f} s")
    assert two["workers"] == 2 and one["workers"] == 1 and one["n_action_steps"] == two["n_action_steps"] == 4
    assert [r["seed"] for r in two["episodes_detail"]] == [EVAL_SEED + 2, EVAL_SEED + 3]
    assert two["episodes_detail"] == one["episodes_detail"]
    assert {k: v for k, v in two.items() if k not in ("workers", "latency_ms_per_chunk")} == \
        {k: v for k, v in one.items() if k not in ("workers", "latency_ms_per_chunk")}
    for out in ("one", "two"):
        assert (tmp_path / out / "episode_000.mp4").is_file() and not (tmp_path / out / "episode_001.mp4").exists()
    with pytest.raises(ValueError, match="checkpoint"):
        evaluate(policy, "StackBlocks-v1", 2, workers=2, max_steps=2)


def test_summary_counts_stages_and_means():
    from envs.evaluate import summarise

    rows = [dict(seed=s, success=st == "placed", steps=10, ik_failures=f, steps_held=h, steps_projected=f - h,
                 steps_at_joint_limit=j, joints_at_limit={"J6": j} if j else {}, stage=st)
            for s, (st, f, h, j) in enumerate([("none", 4, 2, 1), ("lifted", 0, 0, 0), ("placed", 2, 0, 2),
                                               ("grasped", 0, 0, 0)])]
    s = summarise(rows, [5.0, 7.0, 9.0], ("none", "reached", "grasped", "lifted", "placed"))
    assert s["stages"] == {"none": 4, "reached": 3, "grasped": 3, "lifted": 2, "placed": 1}
    assert (s["success_rate"], s["mean_ik_failures"], s["mean_steps_held"], s["latency_ms_per_chunk"]) == (0.25, 1.5, 0.5, 7.0)
    assert s["success_ci95"] == wilson_interval(1, 4)
    assert (s["mean_steps_projected"], s["mean_steps_at_joint_limit"]) == (1.0, 0.75)
    assert s["joints_at_limit"] == {"J1": 0, "J2": 0, "J3": 0, "J4": 0, "J5": 0, "J6": 3}

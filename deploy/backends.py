"""The arm behind one interface: the real PIPER through piper_sdk, or the ManiSkill twin.

    backend.connect(); backend.enable()
    state = backend.state()                 # ArmState(t, q (6,) rad, finger (m, per finger))
    backend.command(q, finger)              # one 200 Hz tick's joint target (already checked by the safety layer)
    backend.disable(); backend.close()      # only after parking (else backend.emergency_stop(), motors on)

Units on the wire (piper_sdk 0.6): joints in 0.001 deg, gripper opening (both fingers together) in 0.001 mm.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np


@dataclass
class ArmState:
    t: float  # s, when the feedback was measured (time.time() for the real arm, sim time for the twin)
    q: np.ndarray  # (6,) rad
    finger: float  # m, opening of each finger (half the gripper's total)


def to_mdeg(q) -> list[int]:
    """rad -> the SDK's integer 0.001 deg."""
    return [round(math.degrees(float(x)) * 1000) for x in q]


def from_mdeg(joints) -> np.ndarray:
    """A piper_sdk joint message (``joint_1`` .. ``joint_6`` in 0.001 deg: feedback or control) -> (6,) rad."""
    mdeg = [joints.joint_1, joints.joint_2, joints.joint_3, joints.joint_4, joints.joint_5, joints.joint_6]
    return np.radians(np.asarray(mdeg, float) / 1000.0)


class PiperSDKBackend:
    """The real arm over SocketCAN (``can_name``), or with ``virtual`` python-can's in-process virtual bus (where
    deploy/sim_arm.py plays the arm)."""

    GRIPPER_EFFORT = 1000  # 0.001 N m: 1 N m, gentle
    feedback_period_s = 0.005  # the arm reports its joints at 200 Hz

    def __init__(self, can_name: str = "can0", virtual: bool = False, speed_percent: int = 100):
        self.can_name, self.virtual, self.speed_percent = can_name, virtual, speed_percent
        self.piper = None

    def connect(self) -> None:
        from piper_sdk import C_PiperInterface_V2  # the optional hardware extra: imported only to drive the arm

        if self.virtual:
            self.piper = C_PiperInterface_V2(self.can_name, judge_flag=False, can_auto_init=False)
            self.piper.CreateCanBus(self.can_name, bustype="virtual", judge_flag=False)
        else:
            self.piper = C_PiperInterface_V2(self.can_name, judge_flag=True)
        self.piper.ConnectPort()

    def enable(self, timeout: float = 5.0) -> None:
        deadline = time.time() + timeout
        while not self.piper.EnablePiper():
            if time.time() > deadline:
                raise TimeoutError(f"{self.can_name}: the arm's motors did not report enabled within {timeout} s")
            time.sleep(0.01)
        self.piper.MotionCtrl_2(0x01, 0x01, self.speed_percent, 0x00)  # CAN command mode, joint moves

    def state(self) -> ArmState:
        msgs = self.piper.GetArmJointMsgs()
        opening_um = self.piper.GetArmGripperMsgs().gripper_state.grippers_angle
        return ArmState(float(msgs.time_stamp), from_mdeg(msgs.joint_state), opening_um / 2e6)

    def command(self, q, finger: float) -> None:
        self.piper.JointCtrl(*to_mdeg(q))
        self.piper.GripperCtrl(round(2 * max(float(finger), 0.0) * 1e6), self.GRIPPER_EFFORT, 0x01, 0)

    def emergency_stop(self) -> None:
        """The firmware's quick stop (the arm halts where it is, motors on)."""
        self.piper.EmergencyStop(0x01)

    def disable(self, timeout: float = 5.0) -> None:
        deadline = time.time() + timeout
        while self.piper.DisablePiper() and time.time() < deadline:
            time.sleep(0.01)

    def close(self) -> None:
        if self.piper is not None:
            self.piper.DisconnectPort()


class TwinBackend:
    """The ManiSkill twin (``action_mode="joint"``) as an arm: the 200 Hz targets of each 10 Hz step are collected
    and handed to the env, whose physics follows them (``PiperTwinEnv.follow_ticks``); time is the simulation's.
    The joints are measured once per step, at the end of its physics (``feedback_period_s``)."""

    def __init__(self, env):
        if env.unwrapped.action_mode != "joint":
            raise ValueError("TwinBackend needs the env made with action_mode='joint'")
        self.env, self.ticks_per_step = env, env.unwrapped.ticks_per_step
        self.feedback_period_s = 1.0 / env.unwrapped.control_freq
        self.t = self.t_measured = 0.0
        self.last_obs, self.last_info = None, None
        self._ticks: list[np.ndarray] = []

    def connect(self) -> None:
        pass

    def enable(self) -> None:
        pass

    def state(self) -> ArmState:
        qpos = self.env.unwrapped.agent.robot.get_qpos()[0].cpu().numpy().astype(float)
        return ArmState(self.t_measured, qpos[:6], float(qpos[6]))

    def command(self, q, finger: float) -> None:
        self._ticks.append(np.asarray(q, float))
        self.t += 1.0 / (self.ticks_per_step * self.env.unwrapped.control_freq)
        if len(self._ticks) == self.ticks_per_step:
            self.env.unwrapped.follow_ticks(self._ticks)
            self._ticks = []
            self.last_obs, _, _, _, self.last_info = self.env.step(np.r_[np.asarray(q, float), finger].astype(np.float32))
            self.t_measured = self.t

    def emergency_stop(self) -> None:
        self.stopped = True  # the twin has nothing to halt; recorded for tests

    def disable(self) -> None:
        pass

    def close(self) -> None:
        pass

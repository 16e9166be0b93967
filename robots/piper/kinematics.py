"""Inverse kinematics of the PIPER's TCP with pytorch-kinematics: a chunk of 10-D poses -> joint waypoints.

    ik = PiperIK()
    result = ik.solve(actions, q_seed)          # actions (T, 10) or (T, 4, 4); q_seed (6,) the current joints
    if not result.ok: print(result.message)     # which step is unreachable and by how much; do not execute

Every waypoint starts from the current joints (one batched solve); a pose that solve misses is solved again from
the previous pose's solution and from the ready pose. Solutions stay inside the joint limits, and the chunk is
rejected when consecutive waypoints jump further than ``max_step`` (a branch flip).

Imperfect poses (the twin and the real arm follow the same rule, :meth:`PiperIK.solve_nearest`): a pose the exact
solve misses is *projected* onto the nearest reachable pose (the solver's closest miss over its seeds, refined by a
few Levenberg-Marquardt steps in the bound's metric) when that is within ``PROJECT_POS`` / ``PROJECT_ROT`` of the
commanded pose and no further than ``max_step`` from the previous waypoint, else the arm *holds* the previous
waypoint.

    result = ik.solve_nearest(actions, q_seed)
    result.status                               # per pose "exact" | "projected" | "held"; result.q always usable
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytorch_kinematics as pk
import torch

from contract.actions import action_to_matrix
from contract.rotations import matrix_to_quat_xyzw
from robots.piper import PIPER_DIR, READY_QPOS

URDF = PIPER_DIR / "piper.urdf"
#: bound of a projected pose: at most this far (m, rad) from the commanded pose, else the arm holds
PROJECT_POS, PROJECT_ROT = 0.03, float(np.radians(20.0))


@dataclass
class IKResult:
    q: np.ndarray  # (T, 6) joint waypoints
    pos_err: np.ndarray  # (T,) metres
    rot_err: np.ndarray  # (T,) radians
    ok: bool
    message: str
    status: tuple = ()  # solve_nearest only: per pose "exact", "projected" or "held"


def pose_matrices(poses) -> torch.Tensor:
    """Poses (T, 10) actions or (T, 4, 4) matrices -> (T, 4, 4) float64; ValueError naming a non-finite pose."""
    poses = np.asarray(poses, float)
    if poses.shape[-1] != 10 and not np.isfinite(poses).all():
        k = int(np.flatnonzero(~np.isfinite(poses.reshape(len(poses), -1)).all(1))[0])
        raise ValueError(f"pose {k} is not finite: {poses[k].tolist()}")
    return action_to_matrix(poses) if poses.shape[-1] == 10 else torch.as_tensor(poses, dtype=torch.float64)


def chain_pose(chain, q) -> np.ndarray:
    """Joint vectors (..., 6) -> the pose (..., 4, 4) of a pytorch_kinematics serial chain's end link, base frame."""
    q = torch.as_tensor(np.asarray(q, float), dtype=torch.float64)
    return chain.forward_kinematics(q.reshape(-1, 6)).get_matrix().reshape(*q.shape[:-1], 4, 4).numpy()


class PiperFK:
    """The URDF's forward kinematics to several links: measured joints -> flange (link6), tcp and wrist-camera
    (camera_link) poses in the base frame."""

    LINKS = ("link6", "tcp", "camera_link")

    def __init__(self):
        urdf = URDF.read_bytes()
        self.chains = {link: pk.build_serial_chain_from_urdf(urdf, link).to(dtype=torch.float64) for link in self.LINKS}

    def pose(self, link: str, q) -> np.ndarray:
        """Joints (..., 6) -> T_base_link (..., 4, 4)."""
        return chain_pose(self.chains[link], q)


class PiperIK:
    def __init__(self, pos_tolerance: float = 5e-4, rot_tolerance: float = np.radians(0.3),
                 max_step: float = 0.6, max_iterations: int = 60, lr: float = 1.0):
        self.chain = pk.build_serial_chain_from_urdf(URDF.read_bytes(), "tcp").to(dtype=torch.float64)
        self.limits = torch.tensor(self.chain.get_joint_limits(), dtype=torch.float64).T  # (6, 2)
        self.pos_tolerance, self.rot_tolerance, self.max_step = pos_tolerance, rot_tolerance, max_step
        self.max_iterations = max_iterations
        self.lr = lr  # full Gauss-Newton steps: twice as fast as 0.5 from a warm start (benchmarks/deploy_timing.py)
        self._atlas = None
        self.patience = 2  # iterations without improvement before solve_nearest's solves stop

    def nearby_seeds(self, T_goal: np.ndarray, k: int = 8) -> np.ndarray:
        """(k, 6) joint vectors whose TCP poses are nearest to T_goal (4, 4), from a fixed atlas of random joint
        samples: starting points for poses far from the current joints, where a few generic seeds miss whole
        regions of the workspace (the tool leaning outwards near the table, for one)."""
        if self._atlas is None:
            lo, hi = self.limits.numpy().T
            q = np.random.default_rng(0).uniform(lo, hi, (50000, 6))
            T = self.forward(q)
            self._atlas = q, T[:, :3, 3], T[:, :3, :3].reshape(-1, 9)
        q, p, R = self._atlas
        d = np.linalg.norm(p - T_goal[:3, 3], axis=1) + 0.03 * np.linalg.norm(R - T_goal[:3, :3].reshape(9), axis=1)
        return q[np.argsort(d)[:k]]

    def forward(self, q) -> np.ndarray:
        """Joint vectors (..., 6) -> TCP poses (..., 4, 4) in the base frame."""
        return chain_pose(self.chain, q)

    def pose_error(self, q, T_goal) -> tuple[np.ndarray, np.ndarray]:
        """Position (m) and rotation (rad) error of FK(q) (..., 6) against goal poses (..., 4, 4)."""
        T = self.forward(q)
        pos = np.linalg.norm(T[..., :3, 3] - T_goal[..., :3, 3], axis=-1)
        R = np.swapaxes(T[..., :3, :3], -1, -2) @ T_goal[..., :3, :3]
        rot = np.arccos(np.clip((np.trace(R, axis1=-2, axis2=-1) - 1) / 2, -1.0, 1.0))
        return pos, rot

    def solve(self, poses, q_seed, extra_seeds=None) -> IKResult:
        """poses (T, 10) actions or (T, 4, 4) TCP poses in the base frame; q_seed (6,) current joints.

        ``extra_seeds`` (M, 6) adds starting points (e.g. for a reachability check far from the current joints);
        per pose, the converged solution nearest to q_seed wins.
        """
        T = pose_matrices(poses)
        seed = np.asarray(q_seed, float).reshape(6)
        seeds = seed[None] if extra_seeds is None else np.vstack([seed, np.asarray(extra_seeds, float).reshape(-1, 6)])
        q, pos_err, rot_err = self._solve(T, seeds, nearest_to=seed, any_converged=extra_seeds is None)
        # A pose far along the chunk can be out of the solver's reach from the current joints: continue from the
        # previous pose's solution, then from the ready pose too (as the twin does); the jump check below still
        # refuses a branch flip.
        for k in np.flatnonzero(~self._converged(pos_err, rot_err)):
            prev = q[k - 1] if k else seed
            qk, pos_k, rot_k = self._solve(T[k:k + 1], np.vstack([prev, READY_QPOS]), nearest_to=prev, any_converged=False)
            if not self._converged(pos_k, rot_k)[0]:
                break  # the chunk is refused at pose k: the rest need not be tried
            q[k], pos_err[k], rot_err[k] = qk[0], pos_k[0], rot_k[0]
        bad = np.flatnonzero(~self._converged(pos_err, rot_err))
        if len(bad):
            k = int(bad[0])
            return IKResult(q, pos_err, rot_err, False, f"pose {k} of {len(q)} is unreachable: off by "
                            f"{pos_err[k] * 1000:.1f} mm and {np.degrees(rot_err[k]):.2f} deg")
        steps = np.abs(np.diff(np.concatenate([seed[None], q]), axis=0)).max(axis=1)
        if steps.max() > self.max_step:
            k = int(steps.argmax())
            return IKResult(q, pos_err, rot_err, False, f"pose {k} jumps {steps[k]:.2f} rad from the previous one "
                            f"(more than {self.max_step}): a branch flip or an out-of-reach chunk")
        return IKResult(q, pos_err, rot_err, True, "ok")

    def solve_nearest(self, poses, q_seed, max_pos: float = PROJECT_POS, max_rot: float = PROJECT_ROT,
                      extra_seeds=None) -> IKResult:
        """Like :meth:`solve`, but every pose gets joints: poses (T, 10) or (T, 4, 4) in the base frame.

        Pose by pose along the chunk, from the previous waypoint (q_seed for the first): the exact solution when
        the solver converges with a step of at most ``max_step``; else the solver's closest miss (seeded from the
        previous waypoint, the ready pose and ``extra_seeds``; clamped to the joint limits; refined by
        :meth:`_refine` towards the nearest reachable pose when it is within twice the bound) when its FK is within
        ``max_pos`` (m) and ``max_rot`` (rad) of the pose and its step is at most ``max_step`` ("projected");
        else the previous waypoint again ("held": the arm stays where it was and the next pose starts from
        there). ``status`` names which; ``pos_err`` / ``rot_err`` are the executed joints' misses (a held pose's
        is the previous waypoint's, measured against the held pose). ``ok`` is True only when all are exact;
        ``message`` names the first pose that is not.
        """
        T = pose_matrices(poses)
        prev = np.asarray(q_seed, float).reshape(6)
        # Both solves stop once no seed improves (an unreachable pose stalls within ~10 iterations; 60 without
        # the stop cost 130 ms a pose here); a reachable pose stopped early is at worst projected, a mm off.
        q, pos_err, rot_err = self._solve(T, prev[None], nearest_to=prev, any_converged=True, no_improvement="all")
        status = []
        more = np.zeros((0, 6)) if extra_seeds is None else np.asarray(extra_seeds, float).reshape(-1, 6)
        for k in range(len(q)):
            if self._converged(pos_err[k:k + 1], rot_err[k:k + 1])[0] and np.abs(q[k] - prev).max() <= self.max_step:
                status.append("exact")
            else:
                cand, pos_c, rot_c = (a[0] for a in self._candidates(T[k:k + 1], np.vstack([prev, READY_QPOS, more]),
                                                                      any_converged=False, no_improvement="all"))
                step = np.abs(cand - prev).max(-1)
                miss = np.maximum(pos_c / max_pos, rot_c / max_rot)  # 1 = on the bound
                # within the step limit: converged nearest to prev, else the smallest miss
                score = np.where(self._converged(pos_c, rot_c), step - 1e3, miss)
                # failed solves and jumps rank last
                score = np.where((step <= self.max_step) & np.isfinite(score), score, np.inf)
                i = int(score.argmin())
                qk, pos_k, rot_k = cand[i], pos_c[i], rot_c[i]
                if score[i] >= 0 and score[i] <= 2.0:  # a miss: the solver's last iterate, refined to the nearest
                    qr = self._refine(qk, T[k].numpy(), max_pos, max_rot)
                    if np.abs(qr - prev).max() <= self.max_step:
                        qk = qr
                        pos_k, rot_k = (e[0] for e in self.pose_error(qk[None], T[k:k + 1].numpy()))
                jump = not np.isfinite(score[i])  # every candidate is a jump (a wrist turn, a branch flip): held
                if not jump and (score[i] < -1e2 or self._converged(pos_k, rot_k)):
                    status.append("exact")
                elif not jump and pos_k <= max_pos and rot_k <= max_rot:
                    status.append("projected")
                else:
                    status.append("held")
                    qk = prev
                    pos_k, rot_k = (e[0] for e in self.pose_error(prev[None], T[k:k + 1].numpy()))
                q[k], pos_err[k], rot_err[k] = qk, pos_k, rot_k
            prev = q[k]
        ok = all(st == "exact" for st in status)
        k = next((k for k, st in enumerate(status) if st != "exact"), 0)
        message = "ok" if ok else (f"pose {k} of {len(q)} is unreachable: {status[k]}, the executed joints miss it "
                                   f"by {pos_err[k] * 1000:.1f} mm and {np.degrees(rot_err[k]):.2f} deg")
        return IKResult(q, pos_err, rot_err, ok, message, tuple(status))

    def _refine(self, q: np.ndarray, T_goal: np.ndarray, max_pos: float, max_rot: float, iterations: int = 15):
        """Joints (6,) -> joints nearer to T_goal (4, 4) in the bound's metric |pos / max_pos, rot / max_rot|
        (3 cm weighs like 20 deg): Levenberg-Marquardt inside the joint limits. The solver's own last iterate on an
        unreachable pose is not the nearest one (it weighs metres like radians and stalls at the edge of reach:
        8.3 mm / 2.0 deg off where 0.4 mm / 1.3 deg is reachable, 2 cm past the edge of reach ahead of the ready pose);
        15 iterations get within about 1 mm and 0.15 deg of where 200 go, in about 70 ms here."""
        lo, hi = self.limits.numpy().T
        w = np.r_[np.full(3, 1 / max_pos), np.full(3, 1 / max_rot)]

        def weighted_error(qq):
            Tq = self.forward(qq)
            x, y, z, qw = matrix_to_quat_xyzw(T_goal[:3, :3] @ Tq[:3, :3].T)
            v = np.array([x, y, z]) * (1 if qw >= 0 else -1)
            n = np.linalg.norm(v)
            rotvec = v * (2 * np.arctan2(n, abs(qw)) / n) if n > 1e-12 else 2 * v
            return w * np.r_[T_goal[:3, 3] - Tq[:3, 3], rotvec]

        e = weighted_error(q)
        cost, lam, J = e @ e, 10.0, None
        for _ in range(iterations):
            if J is None:
                J = w[:, None] * self.chain.jacobian(torch.as_tensor(q[None])).numpy()[0]
            q_new = np.clip(q + J.T @ np.linalg.solve(J @ J.T + lam * np.eye(6), e), lo, hi)
            e_new = weighted_error(q_new)
            if e_new @ e_new < cost:
                q, e, cost, lam, J = q_new, e_new, e_new @ e_new, lam * 0.7, None
            else:
                lam *= 2.0
        return q

    def _solve(self, T: torch.Tensor, seeds: np.ndarray, nearest_to: np.ndarray, any_converged: bool,
               no_improvement=None):
        """Poses T (n, 4, 4) from every seed (M, 6) -> per pose the converged solution nearest to ``nearest_to``
        (else the closest miss): joints (n, 6), position and rotation errors (n,)."""
        cand, pos_all, rot_all = self._candidates(T, seeds, any_converged, no_improvement)
        score = np.where(self._converged(pos_all, rot_all), np.abs(cand - nearest_to).max(-1), 1e3 + pos_all + rot_all)
        best = score.argmin(1)
        rows = np.arange(len(cand))
        return cand[rows, best], pos_all[rows, best], rot_all[rows, best]

    def _candidates(self, T: torch.Tensor, seeds: np.ndarray, any_converged: bool, no_improvement=None):
        """Poses T (n, 4, 4) from every seed (M, 6) -> the solver's final joints, clamped to the limits (n, M, 6),
        and their position and rotation errors (n, M)."""
        ik = pk.PseudoInverseIK(self.chain, joint_limits=self.limits, retry_configs=torch.as_tensor(seeds),
                                pos_tolerance=self.pos_tolerance, rot_tolerance=self.rot_tolerance,
                                max_iterations=self.max_iterations, early_stopping_any_converged=any_converged,
                                early_stopping_no_improvement=no_improvement,
                                early_stopping_no_improvement_patience=self.patience, lr=self.lr)
        sol = ik.solve(pk.Transform3d(matrix=T))
        lo, hi = self.limits.numpy().T
        # the solver may overshoot a limit slightly: clamp, then judge the clamped joints by their own FK
        cand = np.clip(sol.solutions.numpy(), lo, hi)  # (n, M, 6)
        Tg = T.numpy()
        pos_all, rot_all = self.pose_error(cand, np.broadcast_to(Tg[:, None], (*cand.shape[:2], 4, 4)))
        return cand, pos_all, rot_all

    def _converged(self, pos_err: np.ndarray, rot_err: np.ndarray) -> np.ndarray:
        return (pos_err <= self.pos_tolerance) & (rot_err <= self.rot_tolerance)  # NaN is not

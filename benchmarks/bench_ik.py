"""Our damped least-squares IK against mink, side by side on the same targets.

    pip install -e '.[bench]'   # brings mink
    python benchmarks/bench_ik.py

Targets are the gripper poses an expert commands through a one_leg episode (seed 0), tracked one
control step after another, each solver warm-started from its own previous solution with the same
number of iterations. Prints time per solve and the pose error left after each solve.
"""

import time

import mink
import mujoco
import numpy as np

from lerobot_korr.envs import franka
from lerobot_korr.envs.controller import DifferentialIK, rotation_error
from lerobot_korr.envs.experts import make_expert
from lerobot_korr.envs.furniture_env import FurnitureEnv
from lerobot_korr.envs.rotations import matrix_from_rot6d

ITERATIONS = 4


def expert_targets(steps: int = 300) -> list[tuple[np.ndarray, np.ndarray]]:
    env = FurnitureEnv()
    env.reset(seed=0)
    expert = make_expert(env)
    expert.reset()
    targets = []
    for _ in range(steps):
        action = expert.act()
        targets.append((action[:3].astype(float), matrix_from_rot6d(action[3:9])))
        env.step(action)
    return targets


class MinkIK:
    def __init__(self):
        self.model = mujoco.MjModel.from_xml_string(franka.franka_standalone_xml())
        self.configuration = mink.Configuration(self.model)
        self.frame = mink.FrameTask("tcp", "site", position_cost=1.0, orientation_cost=0.5)
        posture = mink.PostureTask(self.model, cost=1e-2)
        q = np.zeros(self.model.nq)
        q[:7] = franka.HOME_QPOS
        posture.set_target(q)
        self.tasks = [self.frame, posture]
        self.limits = [mink.ConfigurationLimit(self.model)]
        self.configuration.update(q)

    def solve(self, pos: np.ndarray, rot: np.ndarray) -> np.ndarray:
        target = mink.SE3.from_rotation_and_translation(mink.SO3.from_matrix(rot), pos)
        self.frame.set_target(target)
        dt = 1.0
        for _ in range(ITERATIONS):
            vel = mink.solve_ik(
                self.configuration, self.tasks, dt, solver="daqp", damping=1e-3, limits=self.limits
            )
            self.configuration.integrate_inplace(vel, dt)
        return self.configuration.q[:7].copy()


def evaluate(solver, fk: DifferentialIK, targets) -> tuple[float, float, float]:
    times, pos_err, rot_err = [], [], []
    for pos, rot in targets:
        start = time.perf_counter()
        q = solver.solve(pos, rot)
        times.append(time.perf_counter() - start)
        p, r = fk.forward(q)
        pos_err.append(np.linalg.norm(p - pos))
        rot_err.append(np.degrees(np.linalg.norm(rotation_error(rot, r))))
    return np.mean(times) * 1e3, float(np.median(pos_err)) * 1e3, float(np.median(rot_err))


def main() -> None:
    targets = expert_targets()
    fk = DifferentialIK()
    ours = DifferentialIK(iterations=ITERATIONS)
    theirs = MinkIK()
    ms_o, pe_o, re_o = evaluate(ours, fk, targets)
    ms_m, pe_m, re_m = evaluate(theirs, fk, targets)
    ms_8, pe_8, re_8 = evaluate(DifferentialIK(iterations=2 * ITERATIONS), fk, targets)
    print(f"{len(targets)} expert targets, {ITERATIONS} iterations per solve, warm-started")
    print(f"{'solver':<12}{'ms/solve':>10}{'median pos err (mm)':>22}{'median rot err (deg)':>22}")
    print(f"{'ours (DLS)':<12}{ms_o:>10.3f}{pe_o:>22.3f}{re_o:>22.3f}")
    print(f"{'mink':<12}{ms_m:>10.3f}{pe_m:>22.3f}{re_m:>22.3f}")
    print(f"{'ours x2 it':<12}{ms_8:>10.3f}{pe_8:>22.3f}{re_8:>22.3f}   (twice the iterations)")
    print(f"ours is {ms_m / ms_o:.1f}x faster")


if __name__ == "__main__":
    main()

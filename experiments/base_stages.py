"""How far a policy gets through one_leg, stage by stage: where the base fails is where a residual must
help. Runs in-process envs in rounds (one process), so it costs about what `lerobot-korr-eval` does.

    python experiments/base_stages.py --policy=policies/dp_one_leg_low --seed=100000 --episodes=16

Stages, each counted once per episode: the tabletop flush in the fixture corner (within 1 cm in x and
y), a leg lifted 3 cm off the table, a leg engaged in a socket's thread, the largest screw fraction
reached, and success. `closest_mm` (at socket `closest_site`) is the smallest offset across a socket's
axis of the mating end of a leg off the table (held), upright (axis within 26 degrees) and less than
2 cm above the socket's seat: engaging takes 3.5 mm. `final_gap_mm` is how far (x, y) the tabletop
stands from flush in the corner when the episode ends. `--output` writes the record as JSON.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--policy", default="policies/dp_one_leg_low")
    parser.add_argument("--randomness", default="low")
    parser.add_argument("--disturbance", action="store_true")
    parser.add_argument("--seed", type=int, default=100_000)
    parser.add_argument("--episodes", type=int, default=16)
    parser.add_argument("--num_envs", type=int, default=8)
    parser.add_argument("--output", default=None)
    parser.add_argument("--expert", action="store_true", help="run the scripted expert instead")
    args = parser.parse_args()

    import lerobot_korr  # noqa: F401
    from lerobot_korr.envs import pieces
    from lerobot_korr.envs.experts import OneLegExpert
    from lerobot_korr.envs.furniture_env import FurnitureEnv
    from lerobot_korr.rl.rollout import observation_to_batch
    from lerobot_korr.scripts.evaluate import load_policy

    torch.set_num_threads(1)
    policy = load_policy(args.policy)
    policy.eval()
    envs = [
        FurnitureEnv("one_leg", args.randomness, args.disturbance, render_mode=None)
        for _ in range(args.num_envs)
    ]
    rows = []
    start = time.time()
    for first in range(args.seed, args.seed + args.episodes, args.num_envs):
        n = min(args.num_envs, args.seed + args.episodes - first)
        obs = [env.reset(seed=first + i)[0] for i, env in enumerate(envs)]
        policy.reset()
        experts = [OneLegExpert(env) for env in envs] if args.expert else None
        if experts:
            for e in experts:
                e.reset()
        stage = [
            dict(
                seed=first + i,
                cornered=None,
                lifted=None,
                engaged=None,
                screw=0.0,
                success=None,
                closest_mm=None,
                closest_site=None,
                final_gap_mm=None,
            )
            for i in range(len(envs))
        ]
        done = np.zeros(len(envs), dtype=bool)
        for step in range(envs[0].episode_length):
            batch = observation_to_batch({k: np.stack([o[k] for o in obs]) for k in obs[0]}, "cpu")
            if experts:
                actions = np.stack([e.act() for e in experts])
            else:
                with torch.no_grad():
                    actions = policy.select_action(batch).numpy()
            for i, env in enumerate(envs):
                if done[i]:
                    continue
                obs[i], _, success, truncated, _ = env.step(actions[i])
                task, d = env.furniture_task, env.world.data
                s = stage[i]
                corner = d.mocap_pos[task.fixture_mocap][:2]
                gap = corner - pieces.TABLETOP_HALF - d.xpos[task.tabletop_id][:2]
                s["final_gap_mm"] = [round(1000 * float(g), 1) for g in gap]
                if s["cornered"] is None and np.all(np.abs(gap) < 0.01):
                    s["cornered"] = step
                legs_z = d.xpos[task.leg_ids][:, 2]
                if s["lifted"] is None and np.any(legs_z > pieces.LEG_HALF_LENGTH + 0.03):
                    s["lifted"] = step
                threads = task.threads
                for leg in np.flatnonzero(legs_z > pieces.LEG_HALF_LENGTH + 0.005):
                    for site in range(len(threads.sites)):
                        end, axis = threads.end_in_site(d, leg, site)
                        if -0.005 < end[2] < 0.02 and axis[2] > 0.9:
                            off = 1000 * float(np.linalg.norm(end[:2]))
                            if s["closest_mm"] is None or off < s["closest_mm"]:
                                s["closest_mm"], s["closest_site"] = round(off, 1), site
                engaged = np.flatnonzero(task.threads.engaged >= 0)
                if len(engaged):
                    if s["engaged"] is None:
                        s["engaged"] = step
                    site = int(task.threads.engaged[engaged[0]])
                    s["screw"] = max(s["screw"], task.threads.screw_fraction(d, site))
                if success:
                    s["success"] = step
                if success or truncated:
                    done[i] = True
            if done[:n].all():
                break
        rows.extend(stage[:n])
        print(f"seeds {first}..{first + n - 1} done, {time.time() - start:.0f} s", flush=True)

    def count(key):
        return sum(r[key] is not None for r in rows)

    screw = np.array([r["screw"] for r in rows])
    from lerobot_korr.rl.evaluation import git_revision, machine_description

    summary = {
        "policy": args.policy,
        "randomness": args.randomness,
        "disturbance": args.disturbance,
        "episodes": len(rows),
        "seeds": [args.seed, args.seed + args.episodes - 1],
        "cornered": count("cornered"),
        "lifted": count("lifted"),
        "engaged": count("engaged"),
        "screw_over_half": int(np.sum(screw > 0.5)),
        "flush_at_end": sum(max(map(abs, r["final_gap_mm"])) < 10 for r in rows),
        "success": count("success"),
        "command": " ".join(["python", *sys.argv]),
        "git_revision": git_revision(Path(__file__).resolve().parents[1]),
        "machine": machine_description(),
        "episodes_detail": rows,
    }
    print(json.dumps({k: v for k, v in summary.items() if k != "episodes_detail"}, indent=1))
    for r in rows:
        print(r)
    if args.output:
        with open(args.output, "w") as f:
            json.dump(summary, f, indent=1)


if __name__ == "__main__":
    main()

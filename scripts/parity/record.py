#!/usr/bin/env python3
"""Record reference traces from Gymnasium's MuJoCo v5 tasks for `envs/tests/parity.rs`.

Every case below runs `gymnasium.make(id, **kwargs)` (Gymnasium 1.4.0 + mujoco 3.17.0, the
versions `scripts/setup.sh` installs) through a few episodes and writes, per case, one JSON file
`<case>.json` into `--out DIR`:

    {"format": 1, "case": ..., "env_id": "Hopper-v5", "max_episode_steps": 1000,
     "versions": {"gymnasium": ..., "mujoco": ..., "numpy": ..., "numpy_norm": "fused"},
     "episodes": [{"seed": 3, "action_scale": 1.5,
                   "reset": {"qpos": [...], "qvel": [...], "obs": [...]},
                   "actions": [[...], ...], "obs": [[...], ...], "reward": [...],
                   "terminated": [...], "truncated": [...],
                   "info": {"reward_forward": [...], "x_velocity": [...], ...}}, ...]}

Actions are float64 and drawn uniformly from `action_scale` times the action range around its
centre, so with a scale of 1.5 about a third of them lie outside the range: Gymnasium does not
clip, MuJoCo clamps `data.ctrl` to `ctrlrange`, and the control cost sees the raw action. Every
episode runs until Gymnasium reports terminated or truncated, as a training loop would.

It also writes `resets.json`: for every task, the qpos and qvel of `RESETS` consecutive resets
(the first seeded), so the Rust side can check its reset noise against Gymnasium's samples.

`numpy_norm` says how this machine's numpy rounds `np.linalg.norm` of a short vector, which the
Reacher, Swimmer and Ant rewards and infos use: OpenBLAS picks its `ddot` kernel for the CPU, and
some kernels fuse each multiply into the add ("fused") while others round the square first
("unfused"). The Rust side mirrors whichever the trace names.

Floats are written with Python's `repr`, which round-trips exactly; the Rust side parses them with
serde_json's `float_roundtrip`. Only the standard library, numpy and gymnasium are used.
"""

import argparse
import fractions
import json
import os
import sys
import time

import gymnasium as gym
import mujoco
import numpy as np

FORMAT = 1

# (case name, env id, make kwargs, [(reset seed, action scale), ...])
# Random actions at 1.5x the range end Hopper, Walker2d and Ant within tens of steps (terminations);
# gentler streams give longer episodes. Reacher, Swimmer and HalfCheetah never terminate: their
# episodes end by truncation at 50 and 1000 steps.
CASES = [
    ("hopper", "Hopper-v5", {}, [(0, 1.5), (1, 1.5), (2, 1.5), (3, 0.2), (4, 0.2)]),
    # A terminating task cut short by the time limit while still healthy.
    ("hopper_limit100", "Hopper-v5", {"max_episode_steps": 100}, [(10, 0.02), (11, 0.02)]),
    ("walker2d", "Walker2d-v5", {}, [(0, 1.5), (1, 1.5), (2, 1.5), (3, 0.3), (4, 0.3)]),
    ("swimmer", "Swimmer-v5", {}, [(0, 1.5), (1, 1.0)]),
    ("reacher", "Reacher-v5", {}, [(s, 1.5) for s in range(6)]),
    ("half_cheetah", "HalfCheetah-v5", {}, [(0, 1.5), (1, 1.0)]),
    ("ant", "Ant-v5", {}, [(0, 1.5), (1, 1.5), (2, 1.5), (3, 1.5), (4, 0.3)]),
]

# Tasks whose reset distribution is sampled, and how many resets each.
RESET_TASKS = ["Hopper-v5", "Walker2d-v5", "Swimmer-v5", "Reacher-v5", "HalfCheetah-v5", "Ant-v5"]
RESETS = 300

# Set by `coincident_case`: the time limit equals the step on which the episode terminates, so
# Gymnasium reports terminated=True and truncated=True together on that step.
COINCIDENT = ("hopper_coincident", "Hopper-v5", 0, 1.5)


def actions_for(env, seed, scale):
    """A float64 action stream that depends only on the seed, the scale and the action space."""
    low = env.action_space.low.astype(np.float64)
    high = env.action_space.high.astype(np.float64)
    centre, half = (low + high) / 2.0, (high - low) / 2.0
    rng = np.random.default_rng(1_000_003 + seed)
    while True:
        yield centre + scale * half * rng.uniform(-1.0, 1.0, size=low.shape)


def record_episode(env, seed, scale):
    obs, _ = env.reset(seed=seed)
    data = env.unwrapped.data
    episode = {
        "seed": seed,
        "action_scale": scale,
        "reset": {
            "qpos": data.qpos.tolist(),
            "qvel": data.qvel.tolist(),
            "obs": obs.tolist(),
        },
        "actions": [],
        "obs": [],
        "reward": [],
        "terminated": [],
        "truncated": [],
        "info": {},
    }
    for action in actions_for(env, seed, scale):
        obs, reward, terminated, truncated, info = env.step(action)
        episode["actions"].append(action.tolist())
        episode["obs"].append(obs.tolist())
        episode["reward"].append(float(reward))
        episode["terminated"].append(bool(terminated))
        episode["truncated"].append(bool(truncated))
        for key, value in info.items():
            episode["info"].setdefault(key, []).append(float(value))
        if terminated or truncated:
            return episode


def episode_length(env_id, seed, scale):
    env = gym.make(env_id)
    env.reset(seed=seed)
    for steps, action in enumerate(actions_for(env, seed, scale), start=1):
        _, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            env.close()
            return steps, terminated


def coincident_case():
    name, env_id, seed, scale = COINCIDENT
    steps, terminated = episode_length(env_id, seed, scale)
    if not terminated:
        sys.exit(f"record: {env_id} seed {seed} did not terminate; pick another seed for {name}")
    return (name, env_id, {"max_episode_steps": steps}, [(seed, scale)])


def norm_rounding():
    """How np.linalg.norm rounds here: "fused", "unfused", or "other" (neither mirrored)."""
    rng = np.random.default_rng(0)
    fused_ok = unfused_ok = True
    for n in (2, 3) * 300:
        v = rng.uniform(-1.0, 1.0, n)
        got = float(np.linalg.norm(v))
        fused = unfused = 0.0
        for x in v.tolist():
            # fma(x, x, fused): exact rational arithmetic, rounded once
            fused = float(fractions.Fraction(x) * fractions.Fraction(x) + fractions.Fraction(fused))
            unfused = unfused + x * x
        fused_ok &= got == float(np.sqrt(fused))
        unfused_ok &= got == float(np.sqrt(unfused))
    return "fused" if fused_ok else "unfused" if unfused_ok else "other"


NORM_ROUNDING = None


def write_case(out, name, env_id, kwargs, episodes):
    env = gym.make(env_id, **kwargs)
    trace = {
        "format": FORMAT,
        "case": name,
        "env_id": env_id,
        "max_episode_steps": env.spec.max_episode_steps,
        "versions": {
            "gymnasium": gym.__version__,
            "mujoco": mujoco.__version__,
            "numpy": np.__version__,
            "numpy_norm": NORM_ROUNDING,
        },
        "episodes": [record_episode(env, seed, scale) for seed, scale in episodes],
    }
    env.close()
    path = os.path.join(out, f"{name}.json")
    with open(path, "w") as f:
        # allow_nan=False: a NaN or infinity would not be valid JSON; none is expected.
        json.dump(trace, f, separators=(",", ":"), allow_nan=False)
    steps = sum(len(e["reward"]) for e in trace["episodes"])
    ends = ", ".join(
        f"{len(e['reward'])}{'T' if e['terminated'][-1] else ''}{'t' if e['truncated'][-1] else ''}"
        for e in trace["episodes"]
    )
    print(f"record: {name:<18} {env_id:<15} {steps:>5} steps, episodes [{ends}]")


def write_resets(out):
    tasks = {}
    for env_id in RESET_TASKS:
        env = gym.make(env_id)
        data = env.unwrapped.data
        qpos, qvel = [], []
        for k in range(RESETS):
            env.reset(seed=12345 if k == 0 else None)
            qpos.append(data.qpos.tolist())
            qvel.append(data.qvel.tolist())
        tasks[env_id] = {
            "init_qpos": env.unwrapped.init_qpos.tolist(),
            "init_qvel": env.unwrapped.init_qvel.tolist(),
            "qpos": qpos,
            "qvel": qvel,
        }
        env.close()
    with open(os.path.join(out, "resets.json"), "w") as f:
        json.dump({"format": FORMAT, "resets": RESETS, "tasks": tasks}, f, separators=(",", ":"))
    print(f"record: resets.json        {len(tasks)} tasks x {RESETS} resets")


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", required=True, help="directory to write the traces into")
    args = parser.parse_args()
    if gym.__version__ != "1.4.0" or mujoco.__version__ != "3.17.0":
        sys.exit(
            f"record: need gymnasium 1.4.0 and mujoco 3.17.0, found {gym.__version__} and "
            f"{mujoco.__version__} (run scripts/setup.sh)"
        )
    os.makedirs(args.out, exist_ok=True)
    start = time.time()
    global NORM_ROUNDING
    NORM_ROUNDING = norm_rounding()
    print(f"record: np.linalg.norm rounds {NORM_ROUNDING} on this machine")
    for case in CASES + [coincident_case()]:
        write_case(args.out, *case)
    write_resets(args.out)
    print(f"record: wrote {len(CASES) + 1} traces and resets.json to {args.out} in {time.time() - start:.1f} s "
          "(T = terminated, t = truncated)")


if __name__ == "__main__":
    main()

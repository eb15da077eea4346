"""Renders a policy's deterministic actions on its task to a GIF (MuJoCo's offscreen renderer).

    python -m mscv_client.render --checkpoint runs/Hopper-v5-mscv-s0/checkpoints --env Hopper-v5 --out hopper.gif
    python -m mscv_client.render --address 127.0.0.1:50051 --out hopper.gif   # the served policy

The policy comes from a learner checkpoint (``--checkpoint``: a run's ``checkpoints`` directory,
one ``iter-N`` directory, or its ``learner.safetensors``) or from a running learner or
policy-server (``--address``). One episode of Gymnasium's own environment, reset with
``--seed``, the mean action each step (no noise), every ``--every``-th frame kept. Rendering is
headless: ``MUJOCO_GL`` defaults to ``egl`` (Debian: ``libegl1`` and ``libegl-mesa0``);
``MUJOCO_GL=osmesa`` (``libosmesa6``) works where there is no EGL. Needs
``gymnasium[mujoco]`` and Pillow (``pip install './clients/python[render]'``)."""

from __future__ import annotations

import argparse
import os
import sys

import numpy as np

from mscv_client.policy import Policy


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m mscv_client.render", description=__doc__.split("\n")[0])
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--checkpoint", help="a learner checkpoint (directory or learner.safetensors)")
    src.add_argument("--address", help="a PolicyService to take the newest policy from")
    p.add_argument("--env", default=None, help="Gymnasium id (default: the served policy's task; required with --checkpoint)")
    p.add_argument("--out", required=True, help="the GIF to write")
    p.add_argument("--seed", type=int, default=0, help="the episode's reset seed")
    p.add_argument("--max-steps", type=int, default=1000)
    p.add_argument("--every", type=int, default=4, help="keep every N-th frame (Hopper: 4 = real time at 31 fps)")
    p.add_argument("--width", type=int, default=320)
    p.add_argument("--height", type=int, default=240)
    p.add_argument("--token", default=None)
    p.add_argument("--ca", default=None, help="CA certificate (PEM) of a TLS server (default: MSCV_TLS_CA)")
    p.add_argument("--server-name", default=None, help="name on the server's certificate, when not the address's host (default: MSCV_TLS_DOMAIN)")
    args = p.parse_args(argv)
    if args.every < 1 or args.max_steps < 1:
        p.error("--every and --max-steps must be positive")
    os.environ.setdefault("MUJOCO_GL", "egl")
    try:
        import gymnasium as gym
        from PIL import Image
    except ImportError as e:
        print(f"render needs gymnasium[mujoco] and Pillow ({e}): pip install './clients/python[render]'", file=sys.stderr)
        return 2

    if args.checkpoint:
        if not args.env:
            p.error("--env is required with --checkpoint (a checkpoint does not name its task)")
        policy = Policy.from_checkpoint(args.checkpoint, env_id=args.env)
    else:
        from mscv_client.client import Client

        with Client(args.address, token=args.token, ca=args.ca, server_name=args.server_name) as client:
            policy = client.get_policy()
    env_id = args.env or policy.env_id
    env = gym.make(env_id, render_mode="rgb_array", width=args.width, height=args.height)
    try:
        if env.observation_space.shape != (policy.obs_dim,):
            print(f"{env_id} observes {env.observation_space.shape}, the policy takes {policy.obs_dim}", file=sys.stderr)
            return 2
        obs, _ = env.reset(seed=args.seed)
        # the renderer may hand back the same buffer each call
        frames = [np.array(env.render(), copy=True)]
        total, steps = 0.0, 0
        for t in range(args.max_steps):
            action = policy.mean(np.asarray(obs, dtype=np.float64)[None, :])[0]
            obs, reward, terminated, truncated, _ = env.step(action.astype(np.float64))
            total += float(reward)
            steps = t + 1
            if steps % args.every == 0:
                frames.append(np.array(env.render(), copy=True))
            if terminated or truncated:
                break
    finally:
        env.close()
    fps = 1.0 / (env.unwrapped.dt * args.every)
    images = [Image.fromarray(f) for f in frames]
    images[0].save(
        args.out,
        save_all=True,
        append_images=images[1:],
        duration=round(1000.0 / fps),
        loop=0,
        optimize=True,
    )
    print(
        f"{env_id}, policy version {policy.version}: {steps} steps, return {total:.1f}; "
        f"{len(frames)} frames at {fps:.0f} fps -> {args.out}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())

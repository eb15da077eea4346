"""Evaluates the served policy in Gymnasium's own environment and prints the returns.

    python -m mscv_client.evaluate --env Hopper-v5 --address 127.0.0.1:50051 --episodes 5

Each step asks the server for the deterministic action (``--local``: computes it here from the
fetched weights, no call per step). Needs ``gymnasium[mujoco]`` (``pip install
'./clients/python[evaluate]'``)."""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np

from mscv_client.client import Client


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m mscv_client.evaluate", description=__doc__.split("\n")[0])
    p.add_argument("--address", default="127.0.0.1:50051", help="the learner's PolicyService")
    p.add_argument("--env", default=None, help="Gymnasium id (default: the policy's own task)")
    p.add_argument("--episodes", type=int, default=5)
    p.add_argument("--seed", type=int, default=0, help="seed of the first episode's reset")
    p.add_argument("--local", action="store_true", help="act with the fetched weights, here")
    p.add_argument("--token", default=None)
    p.add_argument("--ca", default=None, help="CA certificate (PEM) of a TLS server (default: MSCV_TLS_CA)")
    p.add_argument("--server-name", default=None, help="name on the server's certificate, when not the address's host (default: MSCV_TLS_DOMAIN)")
    args = p.parse_args(argv)
    try:
        import gymnasium as gym
    except ImportError:
        print("evaluate needs gymnasium[mujoco]: pip install './clients/python[evaluate]'", file=sys.stderr)
        return 2
    with Client(args.address, token=args.token, ca=args.ca, server_name=args.server_name) as client:
        policy = client.get_policy()
        env_id = args.env or policy.env_id
        env = gym.make(env_id)
        if env.observation_space.shape != (policy.obs_dim,):
            print(f"{env_id} observes {env.observation_space.shape}, the policy takes {policy.obs_dim}", file=sys.stderr)
            return 2
        returns = []
        for ep in range(args.episodes):
            obs, _ = env.reset(seed=args.seed + ep)
            total, done = 0.0, False
            while not done:
                a = policy.act(obs, deterministic=True) if args.local else client.act(obs, deterministic=True)
                obs, r, term, trunc, _ = env.step(np.asarray(a, dtype=np.float64))
                total += float(r)
                done = term or trunc
            returns.append(total)
        env.close()
    print(json.dumps({
        "env": env_id,
        "policy_version": policy.version,
        "episodes": len(returns),
        "mean_return": float(np.mean(returns)),
        "returns": returns,
    }))
    return 0


if __name__ == "__main__":
    sys.exit(main())

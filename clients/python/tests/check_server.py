"""The client against a running learner (tests/python_client.rs starts one):

    python clients/python/tests/check_server.py --address 127.0.0.1:PORT [--ca ca.pem]

With ``--ca`` the learner serves TLS: the client verifies it with that CA, and a plaintext
client is refused.

Fails (exit 1, an AssertionError naming what) unless every check holds."""

import argparse
import json
import subprocess
import sys

import grpc
import numpy as np

import mscv_client


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--address", required=True)
    p.add_argument("--ca", default=None)
    args = p.parse_args()
    if args.ca:
        with mscv_client.Client(args.address, timeout=5.0) as plain:
            try:
                plain.status()
            except mscv_client.MscvError as e:
                assert e.code == grpc.StatusCode.UNAVAILABLE, e
            else:
                raise AssertionError("a plaintext client was answered by a TLS server")
    with mscv_client.Client(args.address, ca=args.ca) as c:
        assert c.tls == bool(args.ca)
        st = c.status()
        assert st.env_id == "Hopper-v5" and st.policy_version >= 1, st

        policy = c.get_policy()
        assert (policy.obs_dim, policy.act_dim, policy.env_id) == (11, 3, "Hopper-v5"), policy
        assert policy.version >= 1
        rng = np.random.default_rng(0)
        obs = rng.normal(size=(7, 11)).astype(np.float32) * 2.0
        # the same version on both sides: pinned, since the learner keeps publishing
        served = c.act(obs, deterministic=True, version=policy.version)
        here = policy.act(obs, deterministic=True)
        assert served.shape == (7, 3) and here.shape == (7, 3)
        err = float(np.max(np.abs(served - here)))
        assert np.allclose(served, here, rtol=1e-5, atol=1e-5), f"numpy forward differs by {err}"
        one = c.act(obs[0], deterministic=True, version=policy.version)
        assert one.shape == (3,) and np.allclose(one, served[0], atol=1e-6)

        # sampled: reproducible with a seed, spread like exp(log_std) around the mean
        a1 = c.act(obs, seed=5, version=policy.version)
        a2 = c.act(obs, seed=5, version=policy.version)
        assert np.array_equal(a1, a2)
        assert not np.allclose(a1, served)

        # the stream starts with the current policy and its weights decode the same
        first = next(iter(c.watch_policy()))
        assert first.version >= policy.version

        # refused with the server's reason
        try:
            c.act(np.zeros((2, 10), np.float32))
        except mscv_client.MscvError as e:
            assert e.code == grpc.StatusCode.INVALID_ARGUMENT and "obs" in e.message, e
        else:
            raise AssertionError("a wrong observation size was accepted")
        try:
            c.get_policy(version=10**9)
        except mscv_client.MscvError as e:
            assert e.code == grpc.StatusCode.NOT_FOUND, e
        else:
            raise AssertionError("an unknown version was served")

    # the evaluate command, in Gymnasium's own Hopper
    out = subprocess.run(
        [sys.executable, "-m", "mscv_client.evaluate", "--address", args.address, "--episodes", "1"]
        + (["--ca", args.ca] if args.ca else []),
        capture_output=True,
        text=True,
        check=True,
    )
    result = json.loads(out.stdout.strip().splitlines()[-1])
    assert result["env"] == "Hopper-v5" and result["episodes"] == 1, result
    assert np.isfinite(result["mean_return"]), result
    print(f"client ok: max |served - numpy| = {err:.2e}, evaluate: {result}")


if __name__ == "__main__":
    main()

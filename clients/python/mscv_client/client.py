"""``Client``: the learner's PolicyService with numpy in and out."""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Iterator, Optional

import grpc
import numpy as np

from mscv_client._proto.mscv.v1 import policy_pb2, policy_pb2_grpc
from mscv_client.policy import Policy


class MscvError(Exception):
    """A call the server refused or could not answer: ``code`` (a ``grpc.StatusCode``) and the
    server's message, which says what was wrong (e.g. "bad shape: obs has 21 values, expected
    22")."""

    def __init__(self, code: grpc.StatusCode, message: str):
        super().__init__(f"{code.name}: {message}")
        self.code = code
        self.message = message


@dataclass(frozen=True)
class Status:
    """The learner's progress (``LearnerStatus``)."""

    iteration: int
    policy_version: int
    env_id: str
    algo: str
    uptime_ms: int
    recent_return: Optional[float]
    recent_episodes: int
    env_steps: int
    waiting_for: str
    models_refused: int


def _call(f, *args, **kwargs):
    try:
        return f(*args, **kwargs)
    except grpc.RpcError as e:
        raise MscvError(e.code(), e.details() or "") from None


def _env(name: str) -> Optional[str]:
    v = os.environ.get(name, "")
    return v or None


class Client:
    """A connection to a learner (or any server of ``mscv.v1.PolicyService``).

    ``token`` is sent as ``authorization: Bearer <token>``; reading needs none. ``timeout`` (s)
    bounds each unary call. Use as a context manager, or call ``close()``.

    TLS: ``ca`` is the PEM file of the CA that signed the server's certificate (default: the
    ``MSCV_TLS_CA`` every process of the project reads); with it the client dials TLS and
    verifies the server, else it dials plaintext. ``server_name`` is the name to verify when the
    certificate is for another name than the address's host (default ``MSCV_TLS_DOMAIN``).
    """

    def __init__(
        self,
        address: str,
        token: Optional[str] = None,
        timeout: float = 10.0,
        ca: Optional[str] = None,
        server_name: Optional[str] = None,
    ):
        self.address = address
        self.timeout = timeout
        self._metadata = (("authorization", f"Bearer {token}"),) if token else ()
        ca = ca or _env("MSCV_TLS_CA")
        server_name = server_name or _env("MSCV_TLS_DOMAIN")
        self.tls = ca is not None
        if ca is not None:
            try:
                with open(ca, "rb") as f:
                    roots = f.read()
            except OSError as e:
                raise ValueError(f"cannot read the CA certificate {ca!r} (ca / MSCV_TLS_CA): {e}") from None
            options = [("grpc.ssl_target_name_override", server_name)] if server_name else []
            self._channel = grpc.secure_channel(
                address, grpc.ssl_channel_credentials(root_certificates=roots), options=options
            )
        else:
            self._channel = grpc.insecure_channel(address)
        self._stub = policy_pb2_grpc.PolicyServiceStub(self._channel)

    def close(self) -> None:
        self._channel.close()

    def __enter__(self) -> "Client":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def act(
        self,
        obs,
        deterministic: bool = False,
        seed: Optional[int] = None,
        version: Optional[int] = None,
    ) -> np.ndarray:
        """Actions for raw observations: ``(batch, obs_dim)`` gives ``(batch, act_dim)``, one
        observation ``(obs_dim,)`` gives ``(act_dim,)``. ``seed`` makes sampled actions
        reproducible; ``version`` pins a retained policy version."""
        x = np.asarray(obs, dtype=np.float32)
        single = x.ndim == 1
        rows = x.reshape(1, -1) if single else x
        if rows.ndim != 2:
            raise ValueError(f"observations of shape {x.shape}: give (obs_dim,) or (batch, obs_dim)")
        req = policy_pb2.ActRequest(
            obs=rows.reshape(-1).tolist(),
            batch_size=rows.shape[0],
            deterministic=deterministic,
        )
        if seed is not None:
            req.seed = seed
        if version is not None:
            req.version = version
        r = _call(self._stub.Act, req, timeout=self.timeout, metadata=self._metadata)
        a = np.asarray(r.actions, dtype=np.float32).reshape(rows.shape[0], r.act_dim)
        return a[0] if single else a

    def get_policy(self, version: Optional[int] = None) -> Policy:
        """The newest policy (or a retained ``version``), its weights decoded to numpy."""
        req = policy_pb2.GetPolicyRequest()
        if version is not None:
            req.version = version
        s = _call(self._stub.GetPolicy, req, timeout=self.timeout, metadata=self._metadata)
        return Policy.from_snapshot(s.weights, version=s.version, env_id=s.env_id)

    def watch_policy(self, have_version: Optional[int] = None) -> Iterator[Policy]:
        """Every new policy as the learner publishes it, starting with the current one (or the
        next after ``have_version``). Ends when the server closes the stream."""
        req = policy_pb2.WatchPolicyRequest()
        if have_version is not None:
            req.have_version = have_version
        stream = self._stub.WatchPolicy(req, metadata=self._metadata)
        try:
            for s in stream:
                yield Policy.from_snapshot(s.weights, version=s.version, env_id=s.env_id)
        except grpc.RpcError as e:
            if e.code() != grpc.StatusCode.CANCELLED:
                raise MscvError(e.code(), e.details() or "") from None
        finally:
            stream.cancel()

    def status(self) -> Status:
        s = _call(
            self._stub.Status, policy_pb2.StatusRequest(), timeout=self.timeout, metadata=self._metadata
        )
        return Status(
            iteration=s.iteration,
            policy_version=s.policy_version,
            env_id=s.env_id,
            algo=s.algo,
            uptime_ms=s.uptime_ms,
            recent_return=s.recent_return if s.HasField("recent_return") else None,
            recent_episodes=s.recent_episodes,
            env_steps=s.env_steps,
            waiting_for=s.waiting_for,
            models_refused=s.models_refused,
        )

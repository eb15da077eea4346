"""Policy snapshots as numpy: the safetensors file PolicySnapshot.weights carries, checked and
decoded, and the policy's forward pass (docs/SNAPSHOT-FORMAT.md in the repository)."""

from __future__ import annotations

import json
import struct
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, List, Optional, Tuple

import numpy as np

_DTYPES = {"F32": np.float32, "F64": np.float64, "I64": np.int64, "U8": np.uint8}
FORMAT = "1"


class SnapshotError(ValueError):
    """A snapshot that is not a valid policy file: bad layout, checksum, format or sizes."""


def _fnv1a64(chunks) -> int:
    h = 0xCBF29CE484222325
    for c in chunks:
        for b in c:
            h = ((h ^ b) * 0x100000001B3) & 0xFFFFFFFFFFFFFFFF
    return h


def read_safetensors(data: bytes) -> Tuple[Dict[str, np.ndarray], Dict[str, str]]:
    """Tensors and metadata of a safetensors file, its ``mscv.checksum`` verified."""
    if len(data) < 8:
        raise SnapshotError("shorter than a safetensors header")
    (n,) = struct.unpack("<Q", data[:8])
    if 8 + n > len(data):
        raise SnapshotError(f"header of {n} bytes in a file of {len(data)}")
    try:
        header = json.loads(data[8 : 8 + n])
    except ValueError as e:
        raise SnapshotError(f"header is not JSON: {e}") from None
    meta = header.pop("__metadata__", {}) or {}
    body = memoryview(data)[8 + n :]
    tensors: Dict[str, np.ndarray] = {}
    raw: Dict[str, bytes] = {}
    for name, t in header.items():
        dtype = _DTYPES.get(t.get("dtype"))
        if dtype is None:
            raise SnapshotError(f"tensor {name}: dtype {t.get('dtype')!r} is not supported")
        start, end = t["data_offsets"]
        if not 0 <= start <= end <= len(body):
            raise SnapshotError(f"tensor {name}: offsets {start}..{end} outside the data")
        buf = bytes(body[start:end])
        shape = tuple(int(d) for d in t["shape"])
        arr = np.frombuffer(buf, dtype=np.dtype(dtype).newbyteorder("<"))
        if arr.size != int(np.prod(shape, dtype=np.int64)):
            raise SnapshotError(f"tensor {name}: {arr.size} values for shape {shape}")
        tensors[name] = arr.reshape(shape).astype(dtype)
        raw[name] = buf
    want = meta.get("mscv.checksum")
    if want is not None:
        chunks: List[bytes] = []
        for k in sorted(meta, key=lambda s: s.encode()):
            if k != "mscv.checksum":
                chunks += [k.encode(), meta[k].encode()]
        for name in sorted(raw, key=lambda s: s.encode()):
            chunks += [name.encode(), raw[name]]
        got = f"{_fnv1a64(chunks):016x}"
        if got != want:
            raise SnapshotError(f"checksum {got} does not match the file's {want}: corrupt")
    return tensors, meta


@dataclass
class Policy:
    """A Gaussian policy: ``a = mu(norm(obs)) + exp(log_std) * eps``, eps ~ N(0, I)."""

    version: int
    env_id: str
    obs_dim: int
    act_dim: int
    #: (weight [in, out], bias [out]) per layer of the mean network, float32
    layers: List[Tuple[np.ndarray, np.ndarray]]
    activation: str
    log_std: np.ndarray
    obs_mean: np.ndarray
    obs_var: np.ndarray
    obs_clip: float
    normalize: bool
    metadata: Dict[str, str] = field(default_factory=dict)

    @classmethod
    def from_snapshot(cls, weights: bytes, version: int = 0, env_id: str = "") -> "Policy":
        """Decodes ``PolicySnapshot.weights``."""
        t, meta = read_safetensors(weights)
        # a learner checkpoint (checkpoints/iter-N/learner.safetensors) holds the same policy
        # tensors beside the optimizer's state
        if meta.get("mscv.kind") not in ("policy", "learner"):
            raise SnapshotError(f"kind {meta.get('mscv.kind')!r}, not a policy")
        if meta.get("mscv.format") != FORMAT:
            raise SnapshotError(f"format {meta.get('mscv.format')!r}; this client reads {FORMAT}")
        try:
            sizes = [int(s) for s in meta["mu.sizes"].split(",")]
            layers = [
                (t[f"mu.{i}.weight"].astype(np.float32), t[f"mu.{i}.bias"].astype(np.float32))
                for i in range(len(sizes) - 1)
            ]
            log_std = t["log_std"].astype(np.float32).reshape(-1)
            mean = t["obs_norm.mean"].astype(np.float64).reshape(-1)
            var = t["obs_norm.var"].astype(np.float64).reshape(-1)
            clip = float(meta["obs_norm.clip"])
            enabled = meta["obs_norm.enabled"] == "true"
        except KeyError as e:
            raise SnapshotError(f"missing {e.args[0]}") from None
        for i, (w, b) in enumerate(layers):
            if w.shape != (sizes[i], sizes[i + 1]) or b.shape != (sizes[i + 1],):
                raise SnapshotError(f"mu layer {i}: {w.shape} and {b.shape} for sizes {sizes}")
        n, m = sizes[0], sizes[-1]
        if log_std.shape != (m,) or mean.shape != (n,) or var.shape != (n,):
            raise SnapshotError("log_std or the normalizer does not fit the network's sizes")
        return cls(
            version=version,
            env_id=env_id,
            obs_dim=n,
            act_dim=m,
            layers=layers,
            activation=meta.get("mu.activation", "tanh"),
            log_std=log_std,
            obs_mean=mean,
            obs_var=var,
            obs_clip=clip,
            normalize=enabled,
            metadata=meta,
        )

    @classmethod
    def from_checkpoint(cls, path: str, env_id: str = "") -> "Policy":
        """The policy of a learner checkpoint: a checkpoint directory (``checkpoints/iter-N``),
        a run's ``checkpoints`` directory (its ``LATEST``), or a ``learner.safetensors`` file."""
        p = Path(path)
        if p.is_dir() and (p / "LATEST").is_file():
            p = p / (p / "LATEST").read_text().strip()
        if p.is_dir():
            p = p / "learner.safetensors"
        policy = cls.from_snapshot(p.read_bytes(), env_id=env_id)
        policy.version = int(policy.metadata.get("version", "0"))
        return policy

    def normalize_obs(self, obs: np.ndarray) -> np.ndarray:
        x = np.asarray(obs, dtype=np.float64)
        if self.normalize:
            x = np.clip((x - self.obs_mean) / np.sqrt(self.obs_var + 1e-8), -self.obs_clip, self.obs_clip)
        return x.astype(np.float32)

    def mean(self, obs: np.ndarray) -> np.ndarray:
        """The mean action of each row of ``obs`` ((batch, obs_dim) or (obs_dim,))."""
        x = self.normalize_obs(self._rows(obs))
        act = np.tanh if self.activation == "tanh" else (lambda z: np.maximum(z, 0.0))
        for i, (w, b) in enumerate(self.layers):
            x = x @ w + b
            if i + 1 < len(self.layers):
                x = act(x)
        return x.astype(np.float32) if np.ndim(obs) > 1 else x[0].astype(np.float32)

    def act(
        self,
        obs: np.ndarray,
        deterministic: bool = False,
        rng: Optional[np.random.Generator] = None,
    ) -> np.ndarray:
        """The mean action, or one sampled around it with the policy's standard deviation."""
        mu = self.mean(obs)
        if deterministic:
            return mu
        rng = rng or np.random.default_rng()
        return (mu + np.exp(self.log_std) * rng.standard_normal(mu.shape)).astype(np.float32)

    def _rows(self, obs: np.ndarray) -> np.ndarray:
        x = np.asarray(obs)
        x = x.reshape(1, -1) if x.ndim == 1 else x
        if x.ndim != 2 or x.shape[1] != self.obs_dim:
            raise ValueError(f"observations of shape {np.shape(obs)}; the policy takes {self.obs_dim} values per row")
        return x

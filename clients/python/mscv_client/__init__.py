"""A Python client for the MSCV learner's ``mscv.v1.PolicyService``.

>>> import mscv_client
>>> with mscv_client.Client("127.0.0.1:50051") as c:
...     print(c.status().iteration)
...     actions = c.act(observations, deterministic=True)   # numpy, (batch, act_dim)
...     policy = c.get_policy()                             # weights as numpy arrays
...     same = policy.act(observations, deterministic=True) # the same numbers, computed here

The generated gRPC stubs are in ``mscv_client._proto`` for everything else (replay's Stats,
the model service).
"""

from mscv_client.client import Client, MscvError, Status
from mscv_client.policy import Policy, SnapshotError, read_safetensors

__all__ = ["Client", "MscvError", "Policy", "SnapshotError", "Status", "read_safetensors"]
__version__ = "0.1.0"

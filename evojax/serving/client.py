"""Small synchronous clients for both protocols, plus an in-process stand-in with the same call.

    with PolicyClient("ws://host:9000") as c:  # msgpack protocol
        c.metadata["horizon"]
        # (H, D); a list -> (B, H, D)
        actions = c.infer({"images": imgs, "prompt": "...", "state": s})
        c.last_timing  # server timing of that request (ms)

    # reference JSON protocol, as its clients send it
    ReferenceClient(url)(request_dict) -> (H, D)
    # the same without a socket (eval without a server)
    InProcessReference(policy)(request_dict) -> (H, D)

Both clients send the server's shared token when given one (`token=`, default $EVOJAX_SERVER_TOKEN)
as 'Authorization: Bearer <token>'.
"""

from __future__ import annotations

import json
import os
import time

import numpy as np
from websockets.sync.client import connect as _connect

from evojax.serving import codec
from evojax.serving import protocols as P


def connect(url: str, token: str | None = None, **kw):
    """A sync websocket connection held open (not as a context manager); `token`: the server's
    shared token (default $EVOJAX_SERVER_TOKEN; none sent when neither is set)."""
    token = token if token is not None else os.environ.get(P.TOKEN_ENV) or None
    if token:
        headers = dict(kw.get("additional_headers") or {})
        kw["additional_headers"] = {**headers, "Authorization": f"Bearer {token}"}
    try:
        return _connect(url, legacy=True, **kw)
    except TypeError:  # websockets without the `legacy` switch
        return _connect(url, **kw)


class ServerError(RuntimeError):
    """The server answered a request with an error."""


class _Connection:
    """A websocket client (`self.ws`) usable as a context manager."""

    def close(self):
        self.ws.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class PolicyClient(_Connection):
    """msgpack-protocol client; reads the server metadata on connect."""

    def __init__(self, url: str, timeout: float | None = 120.0, token: str | None = None):
        self.ws = connect(url, token, max_size=P_MAX, compression=None, open_timeout=timeout)
        self.timeout = timeout
        meta = codec.unpackb(self.ws.recv(timeout))
        if not isinstance(meta, dict) or meta.get("protocol") != P.MSGPACK_PROTOCOL:
            raise ServerError(f"not an evojax msgpack server (first message: {str(meta)[:200]})")
        self.metadata = meta
        self.last_timing: dict = {}
        self.last_roundtrip_ms = 0.0
        self._next_id = 0

    def infer(self, observation):
        """One observation dict -> (H, D); a list of them -> (B, H, D)."""
        batch = isinstance(observation, (list, tuple))
        obs = list(observation) if batch else [observation]
        self._next_id += 1
        rid = self._next_id
        t0 = time.perf_counter()
        self.ws.send(codec.packb({"id": rid, "observations": obs}))
        reply = codec.unpackb(self.ws.recv(self.timeout))
        self.last_roundtrip_ms = 1e3 * (time.perf_counter() - t0)
        if reply.get("type") == "error":
            raise ServerError(reply.get("error"))
        if reply.get("id") != rid:
            raise ServerError(f"reply id {reply.get('id')} != request id {rid}")
        self.last_timing = reply.get("timing", {})
        actions = np.asarray(reply["actions"])
        return actions if batch else actions[0]


P_MAX = 100_000_000


class ReferenceClient(_Connection):
    """Reference JSON protocol: `client(request_dict)` -> (H, D) float array."""

    def __init__(
        self,
        url: str,
        timeout: float | None = 300.0,
        compression: str | None = None,
        token: str | None = None,
    ):
        # compression="deflate" is what the reference's clients negotiate (websockets' default); off
        # by default here since deflating ~9 MB of JSON per request costs about a second of CPU
        self.ws = connect(
            url, token, max_size=2 * P_MAX, open_timeout=timeout, compression=compression
        )
        self.timeout = timeout

    def send_raw(self, text: str) -> str:
        self.ws.send(text)
        return self.ws.recv(self.timeout)

    def __call__(self, request: dict) -> np.ndarray:
        reply = json.loads(self.send_raw(json.dumps(request)))
        if isinstance(reply, dict) and "error" in reply:
            raise ServerError(reply["error"])
        return np.asarray(reply, np.float64)


class InProcessReference:
    """A `Policy` called with reference request dicts (numpy images allowed), no socket or JSON."""

    def __init__(self, policy):
        self.policy = policy

    def __call__(self, request: dict) -> np.ndarray:
        obs = P.reference_observation(request, self.policy)
        return self.policy.infer([obs])[0][0]

    def close(self):
        pass

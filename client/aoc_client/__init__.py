"""aoc-client: the robot's side of an aoc classifier server (``make serve``).

    from aoc_client import Client
    clf = Client("ws://127.0.0.1:8765")
    clf.reset()
    d = clf.step(rgb, K, R_w2c, t_w2c, object_position, candidates)

The same ``reset()`` and ``step(...)`` as the project's ``ActiveClassifier``; the decision comes
back as a :class:`Decision` with the same fields. Python 3.8+, numpy, websockets and msgpack only.
"""

from __future__ import annotations

import itertools
import os
import time

import numpy as np

from aoc_client import wire
from aoc_client.wire import PROTOCOL, SharedArrays, WireError, unpack

__all__ = ["PROTOCOL", "Client", "Decision", "ServerError", "WireError", "sphere_candidates"]
__version__ = "0.1.0"


class ServerError(RuntimeError):
    """The server refused a request; the message says why (the same words as in-process)."""


class Decision:
    """What the classifier says about the current view: ``kind`` ("classify" or "move"),
    ``label``, ``confidence``, ``probs``, the view's ``ambiguity``, and for a move
    ``next_index``, ``next_R_w2c``, ``next_t_w2c``; also ``expected_ambiguity`` or
    ``expected_gain`` per candidate, ``hypotheses``, ``repeated``, and with several groups
    ``group`` and ``group_confidence``."""

    def __init__(self, fields: dict):
        self.__dict__.update(fields)

    def __repr__(self) -> str:
        return f"Decision(kind={self.kind!r}, label={self.label!r}, confidence={self.confidence})"


def sphere_candidates(center, radius: float, elevations_deg, n_azimuths: int) -> dict:
    """Camera poses on circles of constant elevation around ``center``, built on the server
    (the same poses as the project's ``nbv.sphere_candidates``)."""
    return {
        "sphere": {
            "center": np.asarray(center, float),
            "radius": float(radius),
            "elevations_deg": [float(e) for e in elevations_deg],
            "n_azimuths": int(n_azimuths),
        }
    }


def _candidates(c):
    if c is None or isinstance(c, dict):
        return c
    return {"R_w2c": np.asarray(c.R_w2c, float), "t_w2c": np.asarray(c.t_w2c, float)}  # an nbv.Candidates


def _loopback(url: str) -> bool:
    from urllib.parse import urlparse

    return urlparse(url).hostname in ("127.0.0.1", "localhost", "::1")


class Client:
    """One connection to the server, with its own classifier state (two robots never share a
    belief). ``api_key``: the server's key, when it has one. ``session``: a name for a second,
    independent belief on the same connection. ``shared_memory``: leave frames in shared memory
    instead of sending their bytes; by default, when the server is on this machine (a loopback
    URL) and takes them. ``last_timing``: the last call's round trip and the server's time in it
    (ms), the rest the network's and the messages', and after a step how many robots' steps the server
    ran together with it (``together``)."""

    def __init__(
        self, url: str = "ws://127.0.0.1:8765", api_key=None, session=None, timeout: float = 60.0, shared_memory=None
    ):
        import inspect

        from websockets.sync.client import connect

        headers = {"X-API-Key": api_key} if api_key else None
        known = inspect.signature(connect).parameters
        # newer websockets: a connection held outside a with block, and no system proxy for a robot's LAN
        extra = {k: v for k, v in (("legacy", True), ("proxy", None)) if k in known}
        self.ws = connect(
            url, additional_headers=headers, open_timeout=timeout, compression=None, max_size=None, **extra
        )
        self.session, self.timeout = session, timeout
        self._ids = itertools.count(1)
        self.packer = wire.Packer()
        # of the last call: its round trip and the server's share of it, in milliseconds
        self.last_timing = {"round_trip_ms": None, "server_ms": None, "together": None}
        self.shared = None
        if shared_memory is None:  # on the server's own machine, when the server takes it
            shared_memory = _loopback(url) and os.path.isdir(wire.SHARED_DIR)
            shared_memory = shared_memory and bool(self.metadata().get("shared_memory"))
        self.shared = SharedArrays() if shared_memory else None

    def _call(self, op: str, **fields) -> dict:
        rid = next(self._ids)
        request = {"op": op, "id": rid, "protocol": PROTOCOL, **fields}
        if self.session is not None:
            request["session"] = self.session
        t0 = time.perf_counter()
        chunks = self.packer.chunks(request if self.shared is None else self.shared.put(request))
        self.ws.send(chunks[0] if len(chunks) == 1 else chunks)  # a large message as several frames
        del chunks  # the buffer's views: a retry below packs into the same buffer again
        reply = unpack(self.ws.recv(timeout=self.timeout))
        self.last_timing = {
            "round_trip_ms": 1000 * (time.perf_counter() - t0),
            "server_ms": reply.get("server_ms"),
            "together": reply.get("together"),  # a step: how many robots' steps the server ran at once
        }
        if not reply.get("ok") and self.shared is not None and reply.get("error", "").startswith("shared memory:"):
            self.shared.close()  # e.g. a server in a container of its own: send the bytes from now on
            self.shared = None
            return self._call(op, **fields)
        if not reply.get("ok"):
            raise ServerError(reply.get("error", "the server refused the request"))
        return reply

    def metadata(self) -> dict:
        """The group(s), objects, encoder, policy, input sizes and protocol of the server."""
        return self._call("metadata")["metadata"]

    def reset(self) -> None:
        """Forget the views of the previous object."""
        self._call("reset")

    def step(self, rgb, K, R_w2c, t_w2c, object_position=None, candidates=None, depth=None, box=None) -> Decision:
        """One view: classify it, or say where to move (see the project's ``ActiveClassifier.step``)."""
        fields = {"rgb": np.asarray(rgb), "K": np.asarray(K, float), "R_w2c": np.asarray(R_w2c, float)}
        fields["t_w2c"] = np.asarray(t_w2c, float)
        if object_position is not None:
            fields["object_position"] = np.asarray(object_position, float)
        if candidates is not None:
            fields["candidates"] = _candidates(candidates)
        if depth is not None:
            fields["depth"] = np.asarray(depth, np.float32)
        if box is not None:
            fields["box"] = np.asarray(box, float)
        return Decision(self._call("step", **fields)["decision"])

    def close(self) -> None:
        self.ws.close()
        if self.shared is not None:
            self.shared.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

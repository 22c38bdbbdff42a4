"""The classifier server: ``make serve GROUP=foodboxes`` or ``python -m aoc.serve group=foodboxes``.

It loads the ActiveClassifier of a config once (``'groups=[foodboxes,bottles]'``: the group classifier
over several groups, after ``make groups``) and serves ``metadata``, ``reset`` and ``step`` over a websocket:
msgpack maps, numpy arrays as in :mod:`aoc_client.wire`. The robot runs the small ``aoc_client``
package on its own Python. Each connection has its own classifier state, so two robots never
share a belief; a connection may hold up to ``serve.sessions`` named ones. A bad request gets an
error reply of one line, and the server serves on. The same port serves the live view: open
``http://127.0.0.1:8765/`` in a browser while the robot runs (:mod:`aoc.liveview`).

It binds to 127.0.0.1. ``serve.host=0.0.0.0`` needs ``serve.api_key`` (or ``AOC_API_KEY``); every
client then sends it as the ``X-API-Key`` header. Each step runs on one torch thread;
``serve.threads`` steps run at once (default: the usable cores). SIGTERM and Ctrl-C close it.
"""

from __future__ import annotations

import asyncio
import hmac
import itertools
import os
import signal
import sys
import threading
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field

import numpy as np
from omegaconf import DictConfig, OmegaConf

from aoc import liveview
from aoc.app import active_classifier, cli
from aoc_client import wire
from aoc_core.active import inference, nbv
from aoc_core.perception.detection import NoObjectFound

STEP_NEEDS = ("rgb", "K", "R_w2c", "t_w2c")


class RequestError(ValueError):
    """A request the server cannot act on; the reply says why."""


@dataclass
class Session:
    clf: object  # an ActiveClassifier or GroupedActiveClassifier of its own state
    steps: list = field(default_factory=list)  # what the live view shows of the current object


def decision_fields(d: inference.Decision) -> dict:
    """A decision as plain numbers, lists and arrays (what goes on the wire)."""
    out = asdict(d)
    out["hypotheses"] = [[str(n), np.asarray(R, float), float(s)] for n, R, s in d.hypotheses]
    out["probs"] = np.asarray(d.probs, float)
    return out


def candidates_from(spec) -> nbv.Candidates | None:
    """Candidate poses from a request: explicit ``R_w2c (N, 3, 3)`` and ``t_w2c (N, 3)``, or
    ``{"sphere": {center, radius, elevations_deg, n_azimuths}}`` built here."""
    if spec is None:
        return None
    if not isinstance(spec, dict):
        raise RequestError("candidates: a map with R_w2c and t_w2c, or with sphere")
    if "sphere" in spec:
        s = spec["sphere"]
        try:
            return nbv.sphere_candidates(
                np.asarray(s["center"], float), float(s["radius"]), list(s["elevations_deg"]), int(s["n_azimuths"])
            )
        except (KeyError, TypeError, ValueError) as e:
            raise RequestError(f"candidates.sphere: needs center, radius, elevations_deg, n_azimuths ({e})") from e
    R, t = np.asarray(spec.get("R_w2c"), float), np.asarray(spec.get("t_w2c"), float)
    if R.ndim != 3 or R.shape[1:] != (3, 3) or t.shape != (len(R), 3) or not len(R):
        raise RequestError(f"candidates: R_w2c (N, 3, 3) and t_w2c (N, 3), got {R.shape} and {t.shape}")
    if not (np.isfinite(R).all() and np.isfinite(t).all()):
        raise RequestError("candidates: poses must be finite numbers")
    return nbv.Candidates(R, t, np.zeros(len(R)), np.zeros(len(R)))


class Service:
    """What the server does with each message, apart from the network: one call a message, in a
    worker thread. Connections and their sessions live here until the connection closes."""

    def __init__(self, clf, metadata: dict, sessions: int = 8):
        self.clf, self.meta, self.max_sessions = clf, metadata, sessions
        self.connections: dict[int, dict[str, Session]] = {}
        self.lock = threading.Lock()
        self.live = liveview.LiveState()
        self._ids = itertools.count(1)

    def open(self) -> int:
        cid = next(self._ids)
        with self.lock:
            self.connections[cid] = {"": Session(self.clf.fork())}
        return cid

    def close(self, cid: int) -> None:
        with self.lock:
            self.connections.pop(cid, None)

    def sessions(self) -> int:
        with self.lock:
            return sum(len(s) for s in self.connections.values())

    def handle(self, cid: int, raw) -> bytes:
        rid = None
        try:
            req = wire.unpack(raw)
            rid = req.get("id")
            reply = self._dispatch(cid, req)
            return wire.pack({"ok": True, "id": rid, **reply})
        except (RequestError, wire.WireError, NoObjectFound, ValueError, TypeError) as e:
            return wire.pack({"ok": False, "id": rid, "error": str(e).splitlines()[0] if str(e) else type(e).__name__})
        except Exception as e:  # a fault of this request alone: say so and serve on
            return wire.pack({"ok": False, "id": rid, "error": f"internal error: {type(e).__name__}: {e}"})

    def _dispatch(self, cid: int, req: dict) -> dict:
        op = req.get("op")
        if op == "metadata":
            return {"metadata": self.meta | {"sessions": self.sessions()}}
        name = req.get("session") or ""
        if not isinstance(name, str):
            raise RequestError(f"session: a name (text), got {type(name).__name__}")
        mine = self.connections[cid]
        if op == "reset":
            if name not in mine:
                if len(mine) >= self.max_sessions:
                    raise RequestError(f"session {name!r}: this connection holds {self.max_sessions} already")
                mine[name] = Session(self.clf.fork())
            mine[name].clf.reset()
            mine[name].steps = []
            return {"session": name}
        if op == "step":
            if name not in mine:
                raise RequestError(f"unknown session {name!r}; call reset with it first")
            return {"decision": self._step(cid, name, mine[name], req)}
        raise RequestError(f"op: one of metadata, reset, step; got {op!r}")

    def _step(self, cid: int, name: str, s: Session, req: dict) -> dict:
        missing = [k for k in STEP_NEEDS if k not in req]
        if missing:
            raise RequestError(f"step needs {', '.join(missing)}")
        cands = candidates_from(req.get("candidates"))
        extra = {k: req[k] for k in ("box", "depth") if req.get(k) is not None}
        if extra and not isinstance(s.clf, inference.ActiveClassifier):
            raise RequestError(f"{', '.join(extra)}: not taken with several groups")
        position = req.get("object_position")
        d = s.clf.step(req["rgb"], req["K"], req["R_w2c"], req["t_w2c"], position, cands, **extra)
        s.steps.append(d)
        self.live.update(f"{cid}/{name}", req, cands, d, list(s.steps), s.clf)
        return decision_fields(d)


def metadata_of(cfg: DictConfig, clf, groups: list[str]) -> dict:
    enc = clf.members[groups[0]].encoder if len(groups) > 1 else clf.encoder
    names = {g: m.names for g, m in clf.members.items()} if len(groups) > 1 else {groups[0]: clf.names}
    pol = clf.members[groups[0]].policy if len(groups) > 1 else clf.policy
    return {
        "protocol": wire.PROTOCOL,
        "groups": groups,
        "objects": names,
        "encoder": type(enc).__name__,
        "policy": getattr(pol, "name", type(pol).__name__),
        "crop_px": int(clf.size),
        "max_message_mb": float(cfg.serve.max_message_mb),
    }


def load(cfg: DictConfig, preset: str, overrides: list[str]):
    """The classifier a config serves, and the groups it covers."""
    from aoc.groups import grouped_active_classifier

    options = inference.options_from_config(cfg.active, cfg.split.threshold)
    groups = list(cfg.get("groups") or [])
    if len(groups) > 1:
        return grouped_active_classifier(groups, preset, tuple(overrides), **options), groups
    return active_classifier(cfg.group.name, preset, tuple(overrides), **options), [cfg.group.name]


def _authorised(key: str | None):
    def check(connection, request):
        if key and not hmac.compare_digest(request.headers.get("X-API-Key", ""), key):
            return connection.respond(401, "send the server's api key as the X-API-Key header\n")
        return None

    return check


async def run_server(service: Service, host: str, port: int, key: str | None, threads: int, max_bytes: int, ready=None):
    """Serve until SIGTERM or SIGINT; ``ready(port)`` is called once it listens."""
    from websockets.asyncio.server import serve

    pool = ThreadPoolExecutor(threads, thread_name_prefix="step")
    loop = asyncio.get_running_loop()
    check = _authorised(key)

    def process_request(connection, request):
        refused = check(connection, request)
        if refused is not None or request.headers.get("Upgrade", "").lower() == "websocket":
            return refused
        return liveview.respond(service.live, connection, request)  # a browser: the live view

    async def handler(ws):
        cid = service.open()
        try:
            async for message in ws:
                reply = await loop.run_in_executor(pool, service.handle, cid, message)
                await ws.send(reply)
        except Exception:  # the client went away mid-step: nothing of it stays
            pass
        finally:
            service.close(cid)

    stop = loop.create_future()
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, lambda s=sig: stop.done() or stop.set_result(s))
    async with serve(
        handler, host, port, process_request=process_request, max_size=max_bytes, compression=None
    ) as server:
        bound = server.sockets[0].getsockname()[1]
        if ready is not None:
            ready(bound)
        got = await stop
    pool.shutdown(wait=True, cancel_futures=True)
    return got


@cli
def main(cfg: DictConfig) -> None:
    import torch
    from hydra.core.hydra_config import HydraConfig

    from aoc_core.runner import schema

    OmegaConf.set_struct(cfg, False)
    schema.check(OmegaConf.to_container(cfg, resolve=True))
    torch.set_num_threads(1)  # one thread a step, several steps at once: the in-process arithmetic
    preset = HydraConfig.get().runtime.choices["preset"]
    overrides = [
        o for o in HydraConfig.get().overrides.task if o.split("=")[0].lstrip("+~") not in ("group", "groups", "preset")
    ]
    overrides = [o for o in overrides if not o.lstrip("+~").startswith("serve.")]
    s = cfg.serve
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    clf, groups = load(cfg, preset, overrides)
    service = Service(clf, metadata_of(cfg, clf, groups), s.sessions)
    where = f"{s.host}:{s.port}"

    def ready(port):
        print(f"aoc.serve: {', '.join(groups)} on ws://{s.host}:{port} (live view http://{s.host}:{port}/)", flush=True)

    try:
        got = asyncio.run(
            run_server(service, s.host, s.port, s.api_key, s.threads or cores, int(s.max_message_mb * 2**20), ready)
        )
    except OSError as e:
        print(f"error: cannot listen on {where}: {e.strerror or e}", file=sys.stderr)
        sys.exit(1)
    print(f"aoc.serve: stopped ({signal.Signals(got).name})", flush=True)


if __name__ == "__main__":
    main()

"""The classifier server: ``make serve GROUP=foodboxes`` or ``python -m aoc.serve group=foodboxes``.

It loads the ActiveClassifier of a config once (``'groups=[foodboxes,bottles]'``: the group classifier
over several groups, after ``make groups``) and serves ``metadata``, ``reset`` and ``step`` over a websocket:
msgpack maps, numpy arrays as in :mod:`aoc_client.wire`. The robot runs the small ``aoc_client``
package on its own Python. Each connection has its own classifier state, so two robots never
share a belief; a connection may hold up to ``serve.sessions`` named ones. A bad request gets an
error reply of one line, and the server serves on. The same port serves the live view: open
``http://127.0.0.1:8765/`` in a browser while the robot runs (:mod:`aoc.liveview`).

It binds to 127.0.0.1. ``serve.host=0.0.0.0`` needs ``serve.api_key`` (or ``AOC_API_KEY``); every
client then sends it as the ``X-API-Key`` header. Steps run in ``serve.workers`` step processes
(default: the usable cores), each with its own copy of the classifier and one torch thread; a
connection is served by one of them for its whole life (the one with the fewest connections when
it opened). Processes, not threads: much of a step is Python, and two threads of one process
take turns on the interpreter. SIGTERM and Ctrl-C close it.
"""

from __future__ import annotations

import asyncio
import hmac
import ipaddress
import itertools
import multiprocessing
import os
import signal
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field

import numpy as np
from omegaconf import DictConfig, OmegaConf

from aoc import liveview
from aoc.app import active_classifier, cli
from aoc_client import wire
from aoc_core.active import nbv
from aoc_core.perception import compact
from aoc_core.perception.detection import NoObjectFound

# The classifier (torch, Lightning) is imported in the step processes only: the main process that
# holds the sockets starts in a second, and a refused configuration is said at once.

STEP_NEEDS = ("rgb", "K", "R_w2c", "t_w2c")


class RequestError(ValueError):
    """A request the server cannot act on; the reply says why."""


@dataclass
class Session:
    clf: object  # an ActiveClassifier or GroupedActiveClassifier of its own state
    steps: list = field(default_factory=list)  # what the live view shows of the current object


def keep_freed_memory() -> None:
    """Let this process keep the memory it frees for its next allocations (glibc's malloc; a no-op
    elsewhere). By default a buffer of a frame's size is new memory from the kernel every time:
    each copy of a 1 MB request then pays 256 page faults, and a request is copied several times
    on its way to the step (the websocket's reads, the unmasking, the pipe, the arrays)."""
    import ctypes

    try:
        libc = ctypes.CDLL("libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return
    M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3
    mallopt(M_MMAP_THRESHOLD, 32 << 20)  # buffers below 32 MB come from the heap (glibc's largest allowed)
    mallopt(M_TRIM_THRESHOLD, 256 << 20)  # and up to 256 MB freed stays with the process


def error_reply(error: str, rid=None) -> bytes:
    """The reply to a request the server could not act on: one line saying why."""
    return wire.pack({"ok": False, "id": rid, "error": error})


def shared_reader(local: bool, max_bytes: int):
    """How to read the arrays a connection leaves in shared memory: only one from this machine may."""
    return (lambda ref: wire.read_shared(ref, max_bytes)) if local else None


def decision_fields(d) -> dict:
    """An :class:`~aoc_core.active.inference.Decision` as plain numbers, lists and arrays (the wire's)."""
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
        self.local: set[int] = set()  # connections from this machine: they may leave frames in shared memory
        self.max_bytes = int(metadata["max_message_mb"] * 2**20)
        self.lock = threading.Lock()
        self.live = liveview.LiveState()
        self.elsewhere = 0  # sessions held by the server's other step processes
        self.live_cid = None  # the connection of the live view's last step

    def open(self, cid: int, local: bool = False) -> None:
        with self.lock:
            self.connections[cid] = {"": Session(self.clf.fork())}
            if local:
                self.local.add(cid)

    def close(self, cid: int) -> None:
        with self.lock:
            self.connections.pop(cid, None)
            self.local.discard(cid)

    def sessions(self, here_only: bool = False) -> int:
        with self.lock:
            here = sum(len(s) for s in self.connections.values())
        return here if here_only else here + self.elsewhere

    def handle(self, cid: int, raw) -> bytes:
        """The reply to one message (see :meth:`handle_many`)."""
        return self.handle_many([(cid, raw)])[0]

    def handle_many(self, messages: list) -> list[bytes]:
        """The replies to messages ``(connection id, raw bytes)`` that waited together: their steps
        run together (:func:`~aoc_core.active.inference.step_together`, one pass of the networks
        for all), each on its own session. ``server_ms``: how long this took, to tell the step from
        the network."""
        t0 = time.perf_counter()
        replies: list = [None] * len(messages)
        steps = []  # (index, request id, _Step)
        for k, (cid, raw) in enumerate(messages):
            rid = None
            try:
                req = wire.unpack(raw, shared=shared_reader(cid in self.local, self.max_bytes))
                rid = req.get("id")
                got = self._dispatch(cid, req)
                if isinstance(got, _Step):
                    steps.append((k, rid, got))
                else:
                    replies[k] = self._ok(rid, got, t0)
            except Exception as e:
                replies[k] = failure_reply(e, rid)
        for (k, rid, st), d in zip(steps, self._run_steps([st for _, _, st in steps])):
            if isinstance(d, Exception):
                replies[k] = failure_reply(d, rid)
                continue
            st.session.steps.append(d)
            self.live.update(f"{st.cid}/{st.name}", st.req, st.args[5], d, list(st.session.steps), st.session.clf)
            self.live_cid = st.cid  # the connection whose step the live view shows
            replies[k] = self._ok(rid, {"decision": decision_fields(d), "together": len(steps)}, t0)
        return replies

    @staticmethod
    def _ok(rid, reply: dict, t0: float) -> bytes:
        return wire.pack({"ok": True, "id": rid, **reply, "server_ms": 1000 * (time.perf_counter() - t0)})

    def _dispatch(self, cid: int, req: dict):
        op = req.get("op")
        if op == "metadata":
            return {"metadata": self.meta | {"sessions": self.sessions()}}
        name = req.get("session") or ""
        if not isinstance(name, str):
            raise RequestError(f"session: a name (text), got {type(name).__name__}")
        mine = self.connections.get(cid)
        if mine is None:
            raise RequestError("this connection's beliefs were lost (its step process ended); connect again")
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
            return self._step(cid, name, mine[name], req)
        raise RequestError(f"op: one of metadata, reset, step; got {op!r}")

    def _step(self, cid: int, name: str, s: Session, req: dict) -> _Step:
        """A step request, checked as far as the server can (the classifier checks the rest)."""
        from aoc_core.active import inference  # loaded already: this runs where the classifier is

        missing = [k for k in STEP_NEEDS if k not in req]
        if missing:
            raise RequestError(f"step needs {', '.join(missing)}")
        cands = candidates_from(req.get("candidates"))
        extra = {k: req[k] for k in ("box", "depth") if req.get(k) is not None}
        if extra and not isinstance(s.clf, inference.ActiveClassifier):
            raise RequestError(f"{', '.join(extra)}: not taken with several groups")
        args = (req["rgb"], req["K"], req["R_w2c"], req["t_w2c"], req.get("object_position"), cands)
        return _Step(cid, name, s, req, args, extra)

    @staticmethod
    def _run_steps(steps: list[_Step]) -> list:
        """Each step's Decision, or its exception: together when the sessions are of one group's
        classifier, one after another with several groups."""
        from aoc_core.active import inference

        if all(isinstance(st.session.clf, inference.ActiveClassifier) for st in steps):
            calls = [(st.session.clf, (*st.args, st.extra.get("box"), st.extra.get("depth"))) for st in steps]
            return inference.step_together(calls)
        out = []
        for st in steps:
            try:
                out.append(st.session.clf.step(*st.args, **st.extra))
            except Exception as e:
                out.append(e)
        return out


@dataclass
class _Step:
    """A step request that passed the server's own checks, waiting to run."""

    cid: int  # the connection
    name: str  # its session
    session: Session
    req: dict
    args: tuple  # rgb, K, R_w2c, t_w2c, object_position, candidates
    extra: dict  # box, depth


def failure_reply(e: Exception, rid=None) -> bytes:
    """The one-line reply to a request that failed: what was wrong with it, or an internal error."""
    if isinstance(e, (RequestError, wire.WireError, NoObjectFound, ValueError, TypeError)):
        return error_reply(str(e).splitlines()[0] if str(e) else type(e).__name__, rid)
    return error_reply(f"internal error: {type(e).__name__}: {e}", rid)


def metadata_of(cfg: DictConfig, clf, groups: list[str]) -> dict:
    enc = clf.members[groups[0]].encoder if len(groups) > 1 else clf.encoder
    names = {g: m.names for g, m in clf.members.items()} if len(groups) > 1 else {groups[0]: clf.names}
    pol = clf.members[groups[0]].policy if len(groups) > 1 else clf.policy
    books = [b for m in (clf.members.values() if len(groups) > 1 else [clf]) for b in m.codebooks]
    return {
        "protocol": wire.PROTOCOL,
        "groups": groups,
        "objects": names,
        "encoder": type(enc).__name__,
        "policy": getattr(pol, "name", type(pol).__name__),
        "crop_px": int(clf.size),
        "classifier_crop_px": (  # finer with classifier.view_px; each group's own when there are several
            {g: int(m.net_size) for g, m in clf.members.items()} if len(groups) > 1 else int(clf.net_size)
        ),
        "codebook_row_values": int(books[0].embeddings.shape[1]),  # fewer than the encoder's with active.codebook_dims
        "codebook_mb": round(sum(compact.nbytes(b) for b in books) / 2**20, 1),
        "max_message_mb": float(cfg.serve.max_message_mb),
        "shared_memory": os.path.isdir(wire.SHARED_DIR),  # frames of this machine's clients, without their bytes
    }


def load(cfg: DictConfig, preset: str, overrides: list[str]):
    """The classifier a config serves, and the groups it covers."""
    from aoc.groups import grouped_active_classifier
    from aoc_core.active import inference

    options = inference.options_from_config(cfg.active, cfg.split.threshold)
    groups = list(cfg.get("groups") or [])
    if len(groups) > 1:
        return grouped_active_classifier(groups, preset, tuple(overrides), **options), groups
    return active_classifier(cfg.group.name, preset, tuple(overrides), **options), [cfg.group.name]


def _serve_steps(conn, job: dict) -> None:
    """A step process: load the classifier once, then answer the main process's calls in order
    (``open``, ``close``, ``message`` with the raw request after it) until the pipe closes."""
    import torch

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C reaches the whole group: the main process ends us
    keep_freed_memory()
    torch.set_num_threads(1)
    try:
        cfg = OmegaConf.create(job["cfg"])
        clf, groups = load(cfg, job["preset"], job["overrides"])
        service = Service(clf, metadata_of(cfg, clf, groups), job["sessions"])
    except Exception as e:  # said by the main process, in one line
        conn.send(("error", str(e).splitlines()[0] if str(e) else type(e).__name__))
        return
    conn.send(("ready", service.meta))
    while True:
        try:
            op, cid, elsewhere, local = conn.recv()
        except (EOFError, OSError):
            return
        service.elsewhere = elsewhere
        if op == "open":
            service.open(cid, local)
        elif op == "close":
            service.close(cid)
        if op != "messages":
            conn.send(service.sessions(here_only=True))
            continue
        messages = [(c, conn.recv_bytes()) for c in cid]  # several connections' messages that waited together
        step = service.live.step
        replies = service.handle_many(messages)
        for reply in replies:
            conn.send_bytes(reply)
        # the live view's last step, and which message it came from: its frame stays in the main process
        live = service.live.entry(with_rgb=False) if service.live.step != step else None
        which = None if live is None else [c for c, _ in messages].index(service.live_cid)
        conn.send((service.sessions(here_only=True), live, which))


class StepProcess:
    """One step process seen from the main process: its pipe, and one thread that talks to it,
    so that its calls run one at a time, in the order they came."""

    def __init__(self, job: dict, index: int):
        self.job, self.index = job, index
        self.thread = ThreadPoolExecutor(1, thread_name_prefix=f"step{index}")
        self.connections = 0  # open connections it serves
        self.sessions = 0  # sessions it holds, as it said after its last call
        self.lock = threading.Lock()
        self.waiting = []  # (cid, raw, future) of messages not yet sent to the process
        self.last_seen = {}  # cid -> when its last message came
        self._start()

    def _start(self) -> None:
        from aoc_core.runner import workers

        ctx = multiprocessing.get_context("spawn")  # a forked child would share torch's threads' state
        self.conn, child = ctx.Pipe()
        self.proc = ctx.Process(target=_serve_steps, args=(child, self.job), daemon=True, name=f"aoc-step{self.index}")
        with workers._one_blas_thread():  # the processes fill the cores; one BLAS thread each
            self.proc.start()
        child.close()

    def ready(self) -> dict:
        """The classifier's metadata once loaded; :class:`RuntimeError` with the reason when it cannot load."""
        try:
            what, payload = self.conn.recv()
        except (EOFError, OSError):
            raise RuntimeError(f"the step process ended while loading (exit code {self.proc.exitcode})") from None
        if what == "error":
            raise RuntimeError(payload)
        return payload

    def call(self, op: str, cid, elsewhere: int, raws: list | None = None, local: bool = False):
        """``open``/``close`` a connection ``cid``: None. ``messages``: ``raws`` of the connections
        ``cid`` (a list), stepped together; (their replies, the live view's entry or None, which
        message that entry came from). A step process that died answers an error and is started
        again (its connections' beliefs are lost). ``local``: the connection opened comes from this machine."""
        try:
            self.conn.send((op, cid, elsewhere, local))
            if raws is None:
                self.sessions = self.conn.recv()
                return None
            for raw in raws:
                self.conn.send_bytes(raw)
            replies = [self.conn.recv_bytes() for _ in raws]
            self.sessions, live, which = self.conn.recv()
            return replies, live, which
        except (EOFError, OSError):
            self.proc.join(5)
            code = self.proc.exitcode
            self._start()
            self.ready()
            self.sessions = 0
            if op == "open":  # a new connection is served by the new process as if nothing happened
                return self.call(op, cid, elsewhere, local=local)
            if op == "close":
                return None
            error = f"internal error: the step process ended (exit code {code}); connect again"
            return [error_reply(error)] * len(raws), None, None

    def take(self) -> list:
        """The messages waiting for this process, taken off its queue."""
        with self.lock:
            batch, self.waiting = self.waiting, []
        return batch

    def expected(self, batch: list) -> int:
        """How many of this process's other connections sent a message within the last second: a
        robot that steps in a loop, whose next message is on its way."""
        now, have = time.monotonic(), {cid for cid, _, _ in batch}
        with self.lock:
            return sum(1 for cid, t in self.last_seen.items() if cid not in have and now - t < 1.0)

    def stop(self) -> None:
        self.conn.close()
        self.proc.join(10)
        if self.proc.is_alive():
            self.proc.kill()
        self.thread.shutdown(wait=False, cancel_futures=True)


class StepPool:
    """The server's step processes and which connection each serves."""

    def __init__(self, job: dict, n: int, batch_wait_ms: float = 0.0):
        self.batch_wait_s = batch_wait_ms / 1000.0
        self.procs = [StepProcess(job, i) for i in range(n)]
        try:
            metas = [p.ready() for p in self.procs]
        except BaseException:
            self.stop()
            raise
        self.meta = metas[0]
        self.max_bytes = int(self.meta["max_message_mb"] * 2**20)
        self.local: set[int] = set()  # connections from this machine
        self.live = liveview.LiveState()
        self._ids = itertools.count(1)

    def elsewhere(self, proc: StepProcess) -> int:
        return sum(p.sessions for p in self.procs if p is not proc)

    async def open(self, local: bool) -> tuple[int, StepProcess]:
        proc = min(self.procs, key=lambda p: p.connections)  # ties: the first
        proc.connections += 1
        cid = next(self._ids)
        if local:
            self.local.add(cid)
        await self._run(proc, "open", cid, local=local)
        return cid, proc

    async def close(self, cid: int, proc: StepProcess) -> None:
        proc.connections -= 1
        self.local.discard(cid)
        with proc.lock:
            proc.last_seen.pop(cid, None)
        await self._run(proc, "close", cid)

    async def message(self, cid: int, proc: StepProcess, raw) -> bytes:
        if isinstance(raw, str):  # refused here, in the words of the wire format
            try:
                wire.unpack(raw)
            except wire.WireError as e:
                return error_reply(str(e))
        loop = asyncio.get_running_loop()
        done = loop.create_future()
        with proc.lock:
            proc.waiting.append((cid, bytes(raw), done))
            proc.last_seen[cid] = time.monotonic()
        loop.run_in_executor(proc.thread, self._drain, proc, loop)
        return await done

    def _drain(self, proc: StepProcess, loop) -> None:
        """In the process's thread: send every message waiting for it as one batch (the steps of
        several robots run together, one pass of the networks for all). When other connections of
        the process are stepping in a loop, wait up to ``batch_wait_ms`` for their next messages:
        otherwise the robots would take turns, each waiting a whole step for the other's."""
        batch = proc.take()
        if not batch:  # an earlier drain took this message
            return
        deadline = time.monotonic() + self.batch_wait_s
        while self.batch_wait_s > 0 and proc.expected(batch) and time.monotonic() < deadline:
            time.sleep(0.0002)
            batch += proc.take()
        try:
            replies, live, which = proc.call(
                "messages", [c for c, _, _ in batch], self.elsewhere(proc), [r for _, r, _ in batch]
            )
        except Exception as e:  # never leave a robot waiting for a reply that will not come
            replies, live = [failure_reply(RuntimeError(f"{type(e).__name__}: {e}"))] * len(batch), None
        if live is not None:  # the frame stays in the request (or shared memory) until a browser asks for it
            cid, raw = batch[which][:2]
            shared = shared_reader(cid in self.local, self.max_bytes)
            live["rgb"] = lambda: wire.unpack(raw, shared=shared)["rgb"]
            self.live.record(live)
        for (_, _, done), reply in zip(batch, replies):
            loop.call_soon_threadsafe(lambda d=done, r=reply: d.done() or d.set_result(r))

    def _run(self, proc: StepProcess, op: str, cid: int, local: bool = False):
        loop = asyncio.get_running_loop()
        return loop.run_in_executor(proc.thread, lambda: proc.call(op, cid, self.elsewhere(proc), local=local))

    def stop(self) -> None:
        for p in self.procs:
            p.stop()


def _authorised(key: str | None):
    def check(connection, request):
        if key and not hmac.compare_digest(request.headers.get("X-API-Key", ""), key):
            return connection.respond(401, "send the server's api key as the X-API-Key header\n")
        return None

    return check


async def run_server(pool: StepPool, host: str, port: int, key: str | None, max_bytes: int, ready=None):
    """Serve until SIGTERM or SIGINT; ``ready(port)`` is called once it listens."""
    from websockets.asyncio.server import serve

    loop = asyncio.get_running_loop()
    check = _authorised(key)

    def process_request(connection, request):
        refused = check(connection, request)
        if refused is not None or request.headers.get("Upgrade", "").lower() == "websocket":
            return refused
        return liveview.respond(pool.live, connection, request)  # a browser: the live view

    async def handler(ws):
        cid, proc = await pool.open(ipaddress.ip_address(ws.remote_address[0]).is_loopback)
        try:
            async for message in ws:
                await ws.send(await pool.message(cid, proc, message))
        except Exception:  # the client went away mid-step: nothing of it stays
            pass
        finally:
            await pool.close(cid, proc)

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
    return got


@cli
def main(cfg: DictConfig) -> None:
    from hydra.core.hydra_config import HydraConfig

    from aoc_core.runner import schema

    OmegaConf.set_struct(cfg, False)
    schema.check(OmegaConf.to_container(cfg, resolve=True))
    preset = HydraConfig.get().runtime.choices["preset"]
    overrides = [
        o for o in HydraConfig.get().overrides.task if o.split("=")[0].lstrip("+~") not in ("group", "groups", "preset")
    ]
    overrides = [o for o in overrides if not o.lstrip("+~").startswith("serve.")]
    s = cfg.serve
    keep_freed_memory()
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    job = {"cfg": OmegaConf.to_container(cfg, resolve=True), "preset": preset, "overrides": overrides}
    try:
        pool = StepPool(job | {"sessions": s.sessions}, s.workers or cores, s.batch_wait_ms)
    except RuntimeError as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(1)
    where = f"{s.host}:{s.port}"

    def ready(port):
        groups = ", ".join(pool.meta["groups"])
        print(f"aoc.serve: {groups} on ws://{s.host}:{port} (live view http://{s.host}:{port}/)", flush=True)

    try:
        got = asyncio.run(run_server(pool, s.host, s.port, s.api_key, int(s.max_message_mb * 2**20), ready))
    except OSError as e:
        print(f"error: cannot listen on {where}: {e.strerror or e}", file=sys.stderr)
        sys.exit(1)
    finally:
        pool.stop()
    print(f"aoc.serve: stopped ({signal.Signals(got).name})", flush=True)


if __name__ == "__main__":
    main()

"""Step latency in-process and through the classifier server (``make serve``) with 1, 4 and 8
clients at once, on recorded frames, and the size of one request.

Needs the group's ``classifier`` and ``record`` artifacts (built if missing, with the chosen
preset). Each client is its own process running ``aoc_client``; the clients start together and
step through the same frames (a new object every ``active.max_moves + 1`` views). A round of
several clients is compared with the single-client rounds just before and after it. A
single-client round is run by this process, which steps each frame in-process and through the
server one after the other, so both see the machine at the same speed. The request's bytes are
also timed through a bare loopback socket: what any server pays to receive them. Prints
figures; asserts nothing.
"""

import argparse
import json
import os
import signal
import socket
import struct
import subprocess
import sys
import time

# Every step here runs on one thread, the in-process one as the server's step processes do: numpy's
# BLAS reads this when it loads, so it is set before numpy is imported.
os.environ.update({k: "1" for k in ("OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "OMP_NUM_THREADS")})

import numpy as np

from aoc.serve import decision_fields
from aoc_client import wire
from aoc_core.active import inference, nbv
from aoc_core.data import artifacts, bop
from aoc_core.sim import render
from bench.common import ROOT, built, config, python_loop_s, record

WARM_UP = 5
CLIENT = """
import json, sys, time
from pathlib import Path
import numpy as np
from aoc_client import Client
from aoc_core.active import nbv
from aoc_core.data import bop
port, start_at, repeats, every = int(sys.argv[1]), float(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4])
shared = sys.argv[5] == "shared"
scenes = [bop.BopScene(Path(p)) for p in sys.argv[6:]]
frames = [(sc.frame(i), nbv.Candidates.from_scene(sc)) for sc in scenes for i in sc.im_ids]
clf = Client(f"ws://127.0.0.1:{port}", shared_memory=shared)
assert (clf.shared is not None) == shared
for f, c in frames[:5]:
    clf.step(f.rgb, f.K, f.R_w2c, f.t_w2c, f.object_position(), c)
time.sleep(max(0.0, start_at - time.time()))
out = []
for _ in range(repeats):
    for n, (f, c) in enumerate(frames):
        if n % every == 0:
            clf.reset()
        t0 = time.perf_counter()
        clf.step(f.rgb, f.K, f.R_w2c, f.t_w2c, f.object_position(), c)
        out.append([time.perf_counter() - t0, clf.last_timing["server_ms"] / 1000, clf.last_timing["together"]])
clf.close()  # and its shared-memory segment with it
print(json.dumps(out))
"""


ECHO = """
import socket, struct, sys
srv = socket.create_server(("127.0.0.1", 0))
print(srv.getsockname()[1], flush=True)
conn, _ = srv.accept()
conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
reply = bytes(int(sys.argv[1]))
while True:
    head = conn.recv(4, socket.MSG_WAITALL)
    if len(head) < 4:
        break
    conn.recv(struct.unpack("!I", head)[0], socket.MSG_WAITALL)
    conn.sendall(struct.pack("!I", len(reply)) + reply)
"""


def loopback_ms(message: bytes, reply_bytes: int, repeats: int = 60) -> float:
    """The median round trip of ``message`` through a bare TCP socket on this machine to a process
    that only reads it and answers ``reply_bytes``: the part of a step through the server that the
    bytes' own trip takes, whatever the server does."""
    echo = subprocess.Popen([sys.executable, "-c", ECHO, str(reply_bytes)], stdout=subprocess.PIPE, text=True)
    try:
        s = socket.create_connection(("127.0.0.1", int(echo.stdout.readline())))
        s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            s.sendall(struct.pack("!I", len(message)) + message)
            n = struct.unpack("!I", s.recv(4, socket.MSG_WAITALL))[0]
            s.recv(n, socket.MSG_WAITALL)
            times.append(time.perf_counter() - t0)
        s.close()
    finally:
        echo.wait(10)
    return ms(times[5:])


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def ms(x, q=50) -> float:
    return 1000 * float(np.percentile(x, q))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--group", default="foodboxes")
    ap.add_argument("--preset", default="cpu")
    ap.add_argument("--artifacts", default=str(ROOT / "artifacts"))
    ap.add_argument("--scenes", type=int, default=2, help="recorded active scenes whose frames are stepped")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--clients", default="1,4,8", help="clients at once, frames in shared memory (on this machine)")
    ap.add_argument(
        "--sent-clients", default="1,4", help="clients at once, frames sent in the message (another machine)"
    )
    ap.add_argument("--batch-wait-ms", type=float, default=None, help="serve.batch_wait_ms (default: the config's)")
    args = ap.parse_args()
    render.choose_gl_platform("auto")
    common = [f"group={args.group}", f"preset={args.preset}", f"artifacts_dir={args.artifacts}"]
    cfg = config(*common)
    out = built(cfg, "classifier", "record")
    root = artifacts.bop_root(out["record"])
    folders = [bop.scene_folder(root, "test_active", s + 1) for s in range(args.scenes)]
    scenes = [bop.BopScene(f) for f in folders]
    frames = [(sc.frame(i), nbv.Candidates.from_scene(sc)) for sc in scenes for i in sc.im_ids]
    every = cfg.active.max_moves + 1
    f, c = frames[0]
    request = {"op": "step", "rgb": f.rgb, "K": f.K, "R_w2c": f.R_w2c, "t_w2c": f.t_w2c}
    request |= {"object_position": f.object_position(), "candidates": {"R_w2c": c.R_w2c, "t_w2c": c.t_w2c}}
    size = len(wire.pack(request))
    refs = wire.SharedArrays()
    shared_request = refs.put(request)
    shared_size = len(wire.pack(shared_request))

    # in-process: the classifier a robot program would hold, on one torch thread
    import torch

    torch.set_num_threads(1)
    paths = {s: out[s] for s in ("cleanup", "render", "encoder", "codebook", "rank", "classifier")}
    clf = inference.ActiveClassifier.from_artifacts(
        paths, **inference.options_from_config(cfg.active, cfg.split.threshold)
    )
    for f, c in frames[:WARM_UP]:
        clf.step(f.rgb, f.K, f.R_w2c, f.t_w2c, f.object_position(), c)

    def paired(mode: str) -> tuple:
        """One client's round, run here: each frame stepped in-process and through the server one
        after the other (which goes first alternates), so both are timed at the same speed."""
        from aoc_client import Client

        remote = Client(f"ws://127.0.0.1:{port}", shared_memory=mode == "shared")
        for f, c in frames[:WARM_UP]:
            remote.step(f.rgb, f.K, f.R_w2c, f.t_w2c, f.object_position(), c)
        here, there, inside = [], [], []
        for _ in range(args.repeats):
            for n, (f, c) in enumerate(frames):
                if n % every == 0:
                    clf.reset()
                    remote.reset()
                for k in (n % 2, 1 - n % 2):
                    t0 = time.perf_counter()
                    (clf if k == 0 else remote).step(f.rgb, f.K, f.R_w2c, f.t_w2c, f.object_position(), c)
                    (here if k == 0 else there).append(time.perf_counter() - t0)
                inside.append(remote.last_timing["server_ms"] / 1000)
        remote.close()
        return here, there, inside

    port = free_port()
    wait = [] if args.batch_wait_ms is None else [f"serve.batch_wait_ms={args.batch_wait_ms}"]
    server = subprocess.Popen(
        [sys.executable, "-m", "aoc.serve", *common, f"serve.port={port}", *wait],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        text=True,
    )
    print(server.stdout.readline().strip())
    waits = cfg.serve.batch_wait_ms if args.batch_wait_ms is None else args.batch_wait_ms
    print(f"serve.batch_wait_ms={waits}: robots stepping in a loop on one step process are stepped together")
    # Rounds run in this order: 1 client, 4, 1, 8, 1 (per way of sending the frames). This machine's speed
    # drifts over minutes, so each round of several clients is compared with the single-client rounds just
    # before and after it, and a single-client round steps every frame in-process too, right beside it.
    rounds = []  # (mode, clients, each client's round trips, the server's time in each)
    local_rounds = []  # (mode, the in-process steps of a single-client round)
    try:
        plan = []
        for mode, counts in (("shared", args.clients), ("sent", args.sent_clients)):
            many = [int(k) for k in counts.split(",") if k and int(k) > 1]
            if counts:
                plan += [(mode, 1)] + [x for n in many for x in ((mode, n), (mode, 1))]
        for mode, n in plan:
            if n == 1:
                here, there, inside = paired(mode)
                local_rounds.append((mode, here))
                rounds.append((mode, 1, [np.array(there)], [np.array(inside)], [np.ones(len(there))]))
                continue
            start_at = time.time() + 15 + 2 * n  # after every client loaded its frames and warmed up
            procs = [
                subprocess.Popen(
                    [sys.executable, "-c", CLIENT, str(port), str(start_at), str(args.repeats), str(every), mode]
                    + [str(x) for x in folders],
                    cwd=ROOT,
                    stdout=subprocess.PIPE,
                    text=True,
                    env={**os.environ, "OMP_NUM_THREADS": "1"},
                )
                for _ in range(n)
            ]
            got = [np.array(json.loads(p.communicate()[0])) for p in procs]
            rounds.append((mode, n, [g[:, 0] for g in got], [g[:, 1] for g in got], [g[:, 2] for g in got]))
    finally:
        server.send_signal(signal.SIGTERM)
        server.wait(60)
        refs.close()
    local = [t for _, r in local_rounds for t in r]
    f, c = frames[0]
    d = clf.step(f.rgb, f.K, f.R_w2c, f.t_w2c, f.object_position(), c)
    reply = len(wire.pack({"ok": True, "decision": decision_fields(d)}))
    bare = {"sent": loopback_ms(wire.pack(request), reply), "shared": loopback_ms(wire.pack(shared_request), reply)}
    loop = python_loop_s()
    cores = len(os.sched_getaffinity(0))
    print(f"machine: {cores} cores; speed: a pure-Python loop of 10^7 additions took {loop:.2f} s")
    print(f"request: one {f.rgb.shape[1]} x {f.rgb.shape[0]} frame with {len(c)} candidates = {size / 1e6:.2f} MB")
    print(f"  with the frame in shared memory: {shared_size / 1e3:.1f} kB in the message")
    print(f"{len(local_rounds[0][1])} steps per client ({len(frames)} recorded frames x {args.repeats})")
    print(f"{'where':<46} {'median ms':>10} {'p99 ms':>8}   each client's p99 (ms)")
    print(f"{'in-process, one thread':<46} {ms(local):>10.1f} {ms(local, 99):>8.1f}")
    print(f"{'  (each round, medians)':<46} {' '.join(f'{ms(r):.1f}' for _, r in local_rounds)}")
    figures = {"serve_request_mb": round(size / 1e6, 3), "serve_shared_request_kb": round(shared_size / 1e3, 1)}
    figures["serve_inprocess_median_ms"] = round(ms(local), 2)
    figures["serve_inprocess_p99_ms"] = round(ms(local, 99), 2)
    how = {"shared": "frames in shared memory", "sent": "frames in the message"}
    for mode, n, per, _, together in rounds:
        allt = np.concatenate(per)
        name = f"server, {n} client{'s' if n > 1 else ''}, {how[mode]}"
        print(f"{name:<46} {ms(allt):>10.1f} {ms(allt, 99):>8.1f}   {' '.join(f'{ms(x, 99):.0f}' for x in per)}")
        if n > 1:  # how many steps the step process ran at once, on average over the steps
            print(f"  steps run together with others: {np.concatenate(together).mean():.2f} on average")
    for mode in how:
        ones = [r for r in rounds if r[0] == mode and r[1] == 1]
        if not ones:
            continue
        one = np.concatenate([x for r in ones for x in r[2]])
        inside = np.concatenate([x for r in ones for x in r[3]])
        beside = [t for m, r in local_rounds if m == mode for t in r]  # the in-process steps paired with these
        print(f"{how[mode]}, 1 client: median {ms(one) - ms(beside):+.1f} ms over in-process, stepped beside it")
        print(f"  ({ms(beside):.1f} ms); in the step process (unpack, step, pack) {ms(inside):.1f} ms, outside it")
        print(f"  (network, main process) {ms(one - inside):.1f} ms; the request's bytes alone through a bare")
        print(f"  loopback socket: {bare[mode]:.1f} ms")
        figures[f"serve_{mode}_1_client_over_inprocess_ms"] = round(ms(one) - ms(beside), 2)
        figures[f"serve_{mode}_bare_socket_ms"] = round(bare[mode], 2)
        figures[f"serve_{mode}_1_clients_median_ms"] = round(ms(one), 2)
        figures[f"serve_{mode}_1_client_server_median_ms"] = round(ms(inside), 2)
        figures[f"serve_{mode}_1_client_outside_median_ms"] = round(ms(one - inside), 2)
        for i, (m, n, per, _, _) in enumerate(rounds):
            if m != mode or n == 1:
                continue
            single = np.mean([ms(rounds[j][2][0], 99) for j in (i - 1, i + 1)])
            worst = max(ms(x, 99) for x in per)
            print(f"  {n} clients: the worst client's p99 is {worst / single:.2f}x one client's ({single:.1f} ms,")
            print("    the mean of the single-client rounds before and after)")
            figures[f"serve_{mode}_{n}_clients_median_ms"] = round(ms(np.concatenate(per)), 2)
            figures[f"serve_{mode}_{n}_clients_max_p99_ms"] = round(worst, 2)
            figures[f"serve_{mode}_{n}_clients_p99_ratio"] = round(worst / single, 2)
    figures |= {"serve_python_loop_1e7_s": round(loop, 2), "serve_cores": cores}
    record(figures)


if __name__ == "__main__":
    main()

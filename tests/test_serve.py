"""The classifier server and its client, over a real loopback socket: the client in another
process decides as the in-process classifier does, every bad request gets a one-line error and
the server serves on, a client gone mid-step leaves nothing behind, SIGTERM closes it."""

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest

from aoc.app import compose
from aoc_client import Client, ServerError, wire
from aoc_core.active import inference, nbv
from aoc_core.data import artifacts, bop
from tests.conftest import ROOT

pytestmark = pytest.mark.xdist_group("serve")  # one server for the module's tests, in one worker


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start(artifacts_dir, *overrides, env=None):
    port = free_port()
    cmd = [sys.executable, "-m", "aoc.serve", "group=foodboxes", "preset=tiny", f"artifacts_dir={artifacts_dir}"]
    p = subprocess.Popen(
        [*cmd, f"serve.port={port}", *overrides],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, **(env or {})},
    )
    line = p.stdout.readline()  # the ready line, once it listens
    if "aoc.serve:" not in line:
        p.kill()
        raise AssertionError(line + p.stderr.read())
    return p, port


@pytest.fixture(scope="module")
def server(shared):
    p, port = start(shared.artifacts, "serve.workers=1")  # one step process: robots at once share it
    yield p, port, shared
    if p.poll() is None:
        p.send_signal(signal.SIGTERM)
        p.wait(30)


def recorded(shared, scene: int = 1):
    cfg = compose("foodboxes", "tiny", [f"artifacts_dir={shared.artifacts}"])
    from aoc.app import locate

    root = artifacts.bop_root(locate(cfg, "record")["record"][0])
    sc = bop.BopScene(bop.scene_folder(root, "test_active", scene))
    return cfg, sc


def in_process(cfg, shared):
    from aoc.app import active_classifier

    return active_classifier(
        "foodboxes",
        "tiny",
        (f"artifacts_dir={shared.artifacts}",),
        **inference.options_from_config(cfg.active, cfg.split.threshold),
    )


CLIENT = """
import json, os, sys, time
from pathlib import Path
import numpy as np
from aoc_client import Client
from aoc_core.data import bop
port, folder, ready, n = sys.argv[1], sys.argv[2], Path(sys.argv[3]), int(sys.argv[4])
sc = bop.BopScene(Path(folder))
clf = Client(f"ws://127.0.0.1:{port}")
(ready / str(os.getpid())).touch()  # the robots start together, once each has connected
while len(list(ready.iterdir())) < n:
    time.sleep(0.005)
assert clf.shared is not None, "a client on the server's machine leaves its frames in shared memory"
cands = {"R_w2c": np.stack([sc.camera[i]["R_w2c"] for i in sc.im_ids]),
         "t_w2c": np.stack([sc.camera[i]["t_w2c"] for i in sc.im_ids])}
out = []
for start in sc.im_ids[:4]:
    clf.reset()
    i, path = start, []
    for _ in range(4):
        f = sc.frame(i)
        d = clf.step(f.rgb, f.K, f.R_w2c, f.t_w2c, f.object_position(), cands)
        path.append([d.kind, d.label, d.next_index, d.probs.tolist(), d.ambiguity, clf.last_timing["together"]])
        if d.kind == "classify":
            break
        i = sc.im_ids[d.next_index]
    out.append(path)
print(json.dumps(out))
"""


def clients(port: int, sc, n: int, ready: Path) -> list:
    """What ``n`` robots' client processes, stepping at once, decided on the scene's frames."""
    ready.mkdir()
    cmd = [sys.executable, "-c", CLIENT, str(port), str(sc.folder), str(ready), str(n)]
    procs = [subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, text=True) for _ in range(n)]
    outs = [p.communicate(timeout=300)[0] for p in procs]
    assert all(p.returncode == 0 for p in procs)
    return [json.loads(o) for o in outs]


def test_the_client_in_another_process_decides_as_the_in_process_classifier(server, tmp_path):
    p, port, shared = server
    cfg, sc = recorded(shared)
    (remote,) = clients(port, sc, 1, tmp_path / "ready")
    assert_decides_as_in_process(remote, cfg, shared, sc)


def test_robots_stepping_at_once_are_stepped_together_and_each_decides_as_alone(server, tmp_path):
    """Three robots in a loop on one step process: the server steps them together (one pass of the
    networks for all), and each robot's decisions are those of the in-process classifier."""
    p, port, shared = server
    cfg, sc = recorded(shared)
    paths = clients(port, sc, 3, tmp_path / "ready")
    for remote in paths:
        assert_decides_as_in_process(remote, cfg, shared, sc)
    together = [view[5] for remote in paths for path in remote for view in path]
    assert max(together) > 1, together


def assert_decides_as_in_process(remote: list, cfg, shared, sc) -> None:
    clf = in_process(cfg, shared)
    cands = nbv.Candidates.from_scene(sc)
    moved = 0
    for start, path in zip(sc.im_ids[:4], remote):
        clf.reset()
        i = start
        for kind, label, nxt, probs, amb, _ in path:
            f = sc.frame(i)
            d = clf.step(f.rgb, f.K, f.R_w2c, f.t_w2c, f.object_position(), cands)
            assert (d.kind, d.label, d.next_index) == (kind, label, nxt)
            np.testing.assert_array_equal(d.probs, probs)  # the same arithmetic: one torch thread each
            assert d.ambiguity == amb
            if d.kind == "move":
                moved += 1
                i = sc.im_ids[d.next_index]
    assert moved  # the recorded starts include views that ask for a move


def good_step(clf: Client, sc):
    f = sc.frame(sc.im_ids[0])
    return clf.step(f.rgb, f.K, f.R_w2c, f.t_w2c, f.object_position(), nbv.Candidates.from_scene(sc))


def test_bad_requests_get_one_line_errors_and_the_server_serves_on(server):
    p, port, shared = server
    _, sc = recorded(shared)
    f = sc.frame(sc.im_ids[0])
    clf = Client(f"ws://127.0.0.1:{port}")
    clf.reset()
    first = good_step(clf, sc)
    base = {"op": "step", "rgb": f.rgb, "K": f.K, "R_w2c": f.R_w2c, "t_w2c": f.t_w2c}
    base["object_position"] = f.object_position()
    mine, big = wire.SharedArrays(), wire.SharedArrays()  # segments of this test's, as a client's
    shm = mine.put({"rgb": f.rgb})["rgb"]  # the frame, exactly as long as its segment
    cases = {
        "wrong image shape": (base | {"rgb": f.rgb[..., 0]}, "rgb: "),
        "wrong dtype": (base | {"rgb": f.rgb.astype(np.float32)}, "rgb: must be uint8"),
        "NaN pose": (base | {"t_w2c": np.array([np.nan, 0, 0])}, "t_w2c: "),
        "missing field": ({k: v for k, v in base.items() if k != "K"}, "step needs K"),
        "unknown session": (base | {"session": "nobody"}, "unknown session 'nobody'"),
        "unknown op": ({"op": "fly"}, "op: one of metadata, reset, step"),
        "garbage bytes": (b"\x93\xc1\xff garbage", "not a msgpack message"),
        "an array of objects": (
            msgpack.packb({"op": "step", "rgb": {"__nd__": True, "dtype": "|O", "shape": [1], "data": b"x"}}),
            "an array of dtype object is refused",
        ),
        "a path for a shared segment": (base | {"rgb": shm | {"name": "../../etc/passwd"}}, "not a client's"),
        "a shared segment that is not there": (base | {"rgb": shm | {"name": "aoc_" + "0" * 16}}, "no segment aoc_"),
        "a shared array past its segment's end": (base | {"rgb": shm | {"offset": 64}}, "holds fewer bytes"),
        "a shared array over the size limit": (big.put(base | {"rgb": np.zeros((3000, 3000, 3), np.uint8)}), "is more"),
    }
    for name, (request, words) in cases.items():
        raw = request if isinstance(request, bytes) else wire.pack(request)
        clf.ws.send(raw)
        reply = wire.unpack(clf.ws.recv(timeout=30))
        assert reply["ok"] is False and words in reply["error"] and "\n" not in reply["error"], (name, reply)
        clf.reset()
        again = good_step(clf, sc)  # and the next good request is answered as before
        assert (again.kind, again.next_index) == (first.kind, first.next_index), name
        np.testing.assert_array_equal(again.probs, first.probs)
    clf.ws.send("text, not msgpack")
    assert "send binary msgpack frames" in wire.unpack(clf.ws.recv(timeout=30))["error"]
    clf.close()
    mine.close()
    big.close()


def test_frames_in_shared_memory_or_in_the_message_give_the_same_decision(server, monkeypatch):
    p, port, shared = server
    _, sc = recorded(shared)
    monkeypatch.setattr(wire, "FRAGMENT", 4096)  # this group's small frames go in several websocket frames too
    local, sent = Client(f"ws://127.0.0.1:{port}"), Client(f"ws://127.0.0.1:{port}", shared_memory=False)
    assert local.shared is not None and sent.shared is None  # on this machine, shared memory by default
    decisions = []
    for clf in (local, sent):
        clf.reset()
        decisions.append(good_step(clf, sc))
        assert 0 < clf.last_timing["server_ms"] < clf.last_timing["round_trip_ms"]
    a, b = decisions
    assert (a.kind, a.label, a.next_index) == (b.kind, b.label, b.next_index)
    np.testing.assert_array_equal(a.probs, b.probs)
    segment = Path(wire.SHARED_DIR) / local.shared.segment.name
    assert segment.exists()
    local.close()
    sent.close()
    assert not segment.exists()  # a closed client leaves no segment behind


def test_an_oversized_message_is_refused_and_others_are_served(server):
    p, port, shared = server
    _, sc = recorded(shared)
    other = Client(f"ws://127.0.0.1:{port}")
    big = Client(f"ws://127.0.0.1:{port}")
    big.ws.send(wire.pack({"op": "step", "rgb": np.zeros((3000, 3000, 3), np.uint8)}))  # 27 MB > 16 MB
    from websockets.exceptions import ConnectionClosed

    with pytest.raises(ConnectionClosed) as e:
        big.ws.recv(timeout=30)
    assert e.value.rcvd.code == 1009  # "message too big", said in the close frame
    fragments = Client(f"ws://127.0.0.1:{port}", shared_memory=False)  # the same bytes in 64 kB frames
    with pytest.raises(ConnectionClosed) as e:
        fragments.step(np.zeros((3000, 3000, 3), np.uint8), np.eye(3), np.eye(3), np.zeros(3))
    assert e.value.rcvd.code == 1009
    other.reset()
    assert good_step(other, sc).kind in ("move", "classify")
    other.close()


def _step_processes(pid: int) -> list[int]:
    """The server's step processes (its spawned children, not multiprocessing's resource tracker)."""
    kids = []
    for task in Path(f"/proc/{pid}/task").iterdir():
        kids += [int(k) for k in (task / "children").read_text().split()]
    return [k for k in kids if b"resource_tracker" not in Path(f"/proc/{k}/cmdline").read_bytes()]


def test_a_killed_step_process_is_replaced_and_its_clients_are_told_in_one_line(server):
    p, port, shared = server
    _, sc = recorded(shared)
    clf = Client(f"ws://127.0.0.1:{port}")
    clf.reset()
    first = good_step(clf, sc)
    killed = _step_processes(p.pid)
    assert killed, "the server runs its steps in processes of its own"
    for k in killed:
        os.kill(k, signal.SIGKILL)
    with pytest.raises(ServerError, match=r"the step process ended \(exit code -9\); connect again"):
        good_step(clf, sc)
    with pytest.raises(ServerError, match="this connection's beliefs were lost"):
        good_step(clf, sc)  # nothing is made up for it: its belief is gone
    clf.close()
    again = Client(f"ws://127.0.0.1:{port}")  # a new connection is served as before
    again.reset()
    d = good_step(again, sc)
    assert (d.kind, d.next_index) == (first.kind, first.next_index)
    np.testing.assert_array_equal(d.probs, first.probs)
    assert p.poll() is None
    again.close()


def test_two_connections_hold_beliefs_of_their_own_and_a_dropped_client_leaves_none(server):
    p, port, shared = server
    cfg, sc = recorded(shared)
    a, b = Client(f"ws://127.0.0.1:{port}"), Client(f"ws://127.0.0.1:{port}")
    a.reset()
    b.reset()
    cands = nbv.Candidates.from_scene(sc)
    f0, f1 = sc.frame(sc.im_ids[0]), sc.frame(sc.im_ids[3])
    a.step(f0.rgb, f0.K, f0.R_w2c, f0.t_w2c, f0.object_position(), cands)
    db = b.step(f1.rgb, f1.K, f1.R_w2c, f1.t_w2c, f1.object_position(), cands)
    fresh = in_process(cfg, shared)
    fresh.reset()
    alone = fresh.step(f1.rgb, f1.K, f1.R_w2c, f1.t_w2c, f1.object_position(), cands)
    np.testing.assert_array_equal(db.probs, alone.probs)  # b's first view, untouched by a's
    watcher = Client(f"ws://127.0.0.1:{port}")
    before = watcher.metadata()["sessions"]
    a.ws.send(wire.pack({"op": "step", "rgb": f0.rgb, "K": f0.K, "R_w2c": f0.R_w2c, "t_w2c": f0.t_w2c}))
    a.ws.close()  # gone before the reply
    b.close()
    deadline = time.time() + 20
    while watcher.metadata()["sessions"] != before - 2 and time.time() < deadline:
        time.sleep(0.2)
    assert watcher.metadata()["sessions"] == before - 2 == 1  # the watcher's own alone
    watcher.close()


ENDS_WITHOUT_CLOSE = """
import sys
from pathlib import Path
from aoc_client import Client
from aoc_core.active import nbv
from aoc_core.data import bop
sc = bop.BopScene(Path(sys.argv[2]))
clf = Client(f"ws://127.0.0.1:{sys.argv[1]}")
f = sc.frame(sc.im_ids[0])
clf.step(f.rgb, f.K, f.R_w2c, f.t_w2c, f.object_position(), nbv.Candidates.from_scene(sc))
print(clf.shared.segment.name, flush=True)
"""  # and the program ends, close() never called


def test_a_client_that_ends_without_close_leaves_no_shared_memory_behind(server):
    p, port, shared = server
    _, sc = recorded(shared)
    r = subprocess.run(
        [sys.executable, "-c", ENDS_WITHOUT_CLOSE, str(port), str(sc.folder)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 0, r.stderr
    name = r.stdout.split()[-1]
    assert name.startswith("aoc_")
    assert not os.path.exists(os.path.join(wire.SHARED_DIR, name))
    assert "leaked shared_memory" not in r.stderr  # removed by the client itself, not the tracker's cleanup


def _own_address() -> str | None:
    """This machine's address on its network (not loopback), if it has one."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            s.connect(("192.0.2.1", 9))  # no packet leaves: it only picks the interface
        except OSError:
            return None
        ip = s.getsockname()[0]
    return None if ip.startswith("127.") or ip == "0.0.0.0" else ip


def test_other_machines_need_an_api_key_and_every_client_sends_it(shared):
    r = subprocess.run(
        [sys.executable, "-m", "aoc.serve", "preset=tiny", f"artifacts_dir={shared.artifacts}", "serve.host=0.0.0.0"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        env={k: v for k, v in os.environ.items() if k != "AOC_API_KEY"},
    )
    assert r.returncode == 1 and r.stderr.strip().startswith("error: serve.host: 0.0.0.0 lets other machines in")
    p, port = start(  # compact codebooks too: the server's config reaches the classifier it loads
        shared.artifacts,
        "serve.host=0.0.0.0",
        "serve.workers=1",
        "active.codebook_dims=8",
        env={"AOC_API_KEY": "s3cret"},
    )
    try:
        from websockets.exceptions import InvalidStatus

        with pytest.raises(InvalidStatus) as e:
            Client(f"ws://127.0.0.1:{port}")
        assert e.value.response.status_code == 401
        with Client(f"ws://127.0.0.1:{port}", api_key="s3cret") as c:
            meta = c.metadata()
            assert meta["objects"] == {"foodboxes": ["strawberry", "blueberry"]} and meta["codebook_row_values"] == 8
        ip = _own_address()
        if ip is not None:  # a client from another machine, as this machine's own network address
            _, sc = recorded(shared)
            f = sc.frame(sc.im_ids[0])
            with Client(f"ws://{ip}:{port}", api_key="s3cret") as c:
                assert c.shared is None  # not a loopback address: the bytes travel
                refs = wire.SharedArrays()
                req = refs.put({"op": "step", "rgb": f.rgb, "K": f.K, "R_w2c": f.R_w2c, "t_w2c": f.t_w2c})
                c.ws.send(wire.pack(req))
                assert "taken only from a client on the server's own machine" in wire.unpack(c.ws.recv(30))["error"]
                refs.close()
        p.send_signal(signal.SIGTERM)
        out, err = p.communicate(timeout=30)
        assert p.returncode == 0 and "aoc.serve: stopped (SIGTERM)" in out, err[-1000:]
    finally:
        if p.poll() is None:
            p.kill()


def test_the_client_is_python_3_8_and_needs_no_torch(tmp_path):
    ruff = ROOT / ".venv" / "bin" / "ruff"
    r = subprocess.run([str(ruff), "check", "--target-version", "py38", "--select", "UP,E,F", str(ROOT / "client")])
    assert r.returncode == 0
    planted = tmp_path / "new.py"
    planted.write_text("def f(x: int | None):\n    match x:\n        case _:\n            return x\n")
    r = subprocess.run([str(ruff), "check", "--target-version", "py38", str(planted)], capture_output=True, text=True)
    assert r.returncode != 0  # the check sees newer syntax when there is some
    import tomllib

    meta = tomllib.loads((ROOT / "client" / "pyproject.toml").read_text())["project"]
    assert meta["requires-python"] == ">=3.8" and not any("torch" in d for d in meta["dependencies"])


@pytest.mark.slow
def test_the_client_installs_and_imports_in_a_venv_without_torch(tmp_path):
    venv = tmp_path / "robot"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
    py = venv / "bin" / "python"
    r = subprocess.run(
        [str(py), "-m", "pip", "install", "--quiet", str(ROOT / "client")], capture_output=True, text=True, timeout=600
    )
    assert r.returncode == 0, r.stderr[-2000:]
    code = "import importlib.util, aoc_client; print(importlib.util.find_spec('torch') is None, aoc_client.PROTOCOL)"
    r = subprocess.run([str(py), "-c", code], capture_output=True, text=True, cwd=tmp_path)
    assert r.stdout.split() == ["True", "1"], r.stderr


def _devtools(port: int, timeout: float = 30.0):
    """The first page of a headless Chromium listening for DevTools on ``port``."""
    import urllib.request

    deadline = time.time() + timeout
    while True:
        try:
            with urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=2) as r:
                pages = [t for t in json.loads(r.read()) if t.get("type") == "page"]
            if pages:
                return pages[0]["webSocketDebuggerUrl"]
        except OSError:
            pass
        if time.time() > deadline:
            raise AssertionError("headless Chromium did not open its page")
        time.sleep(0.3)


def test_the_live_view_loads_in_headless_chromium_and_follows_the_robot(server, tmp_path):
    import shutil

    from websockets.sync.client import connect

    browser = shutil.which("chromium") or shutil.which("chromium-browser")
    if browser is None:
        pytest.skip("chromium is not installed (make test installs Debian's chromium when apt-get can)")
    p, port, shared = server
    _, sc = recorded(shared)
    debug = free_port()
    chrome = subprocess.Popen(
        [
            browser,
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            f"--remote-debugging-port={debug}",
            "--remote-allow-origins=*",
            f"--user-data-dir={tmp_path / 'profile'}",
            f"http://127.0.0.1:{port}/",
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        page = connect(_devtools(debug), max_size=None, legacy=True)
        ids = iter(range(1, 10**6))

        def read() -> tuple[int, str, str]:
            expr = "[document.body.dataset.step, document.body.dataset.imagesLoaded, document.body.innerText]"
            page.send(json.dumps({"id": next(ids), "method": "Runtime.evaluate", "params": {"expression": expr,
                                  "returnByValue": True}}))  # fmt: skip
            while True:
                msg = json.loads(page.recv(timeout=30))
                if "result" in msg:
                    # about:blank comes first: its body has no data attributes until our page loads
                    step, loaded, text = msg["result"]["result"].get("value") or (None, None, "")
                    return int(step or 0), loaded or "0/0", text or ""

        def wait(ok, what):
            deadline = time.time() + 30
            while time.time() < deadline:
                got = read()
                if ok(*got):
                    return got
                time.sleep(0.3)
            raise AssertionError(f"{what}: the page shows {got[:2]}")

        clf = Client(f"ws://127.0.0.1:{port}")
        clf.reset()
        good_step(clf, sc)
        first, loaded, text = wait(lambda s, l, t: s > 0 and l == "2/2", "the first step with both pictures")
        assert "Belief" in text and "strawberry" in text and "blueberry" in text
        f = sc.frame(sc.im_ids[2])
        d = clf.step(f.rgb, f.K, f.R_w2c, f.t_w2c, f.object_position(), nbv.Candidates.from_scene(sc))
        step, loaded, text = wait(lambda s, l, t: s > first and l == "2/2", "the page after another step")
        assert d.label in text and text.count("move") + text.count("classify") >= 2  # two views in the history
        # the process that holds the sockets and draws the page never loaded the classifier
        assert "libtorch" not in Path(f"/proc/{p.pid}/maps").read_text()
        clf.close()
        page.close()
    finally:
        chrome.kill()
        chrome.wait(10)


def test_the_client_packs_into_one_reused_buffer_and_sends_it_in_fragments():
    frame = np.random.default_rng(0).integers(0, 256, (480, 640, 3), np.uint8)
    message = {
        "op": "step",
        "rgb": frame,
        "K": np.eye(3),
        "empty": np.zeros((0, 3)),
        "T": np.arange(6.0).reshape(3, 2).T,
    }
    message["scalar"] = np.array(0.5)  # a 0-d array stays 0-d
    packer = wire.Packer()
    chunks = packer.chunks(message)
    assert len(chunks) > 1 and all(len(c) <= wire.FRAGMENT for c in chunks)
    joined = b"".join(bytes(c) for c in chunks)
    assert joined == wire.pack(message)  # the same message as one piece
    back = wire.unpack(joined)
    for k in ("rgb", "K", "empty", "T", "scalar"):
        np.testing.assert_array_equal(back[k], message[k], strict=True)  # values, shapes and dtypes
    first = packer._packer
    held = packer.chunks({"op": "reset"})  # the last message's views are still held here: a new buffer
    assert packer._packer is not first and wire.unpack(bytes(held[0])) == {"op": "reset"}
    del chunks, held
    packer.chunks({"op": "metadata"})
    again = packer._packer
    packer.chunks(message)
    assert packer._packer is again  # once the views are dropped, the buffer is reused


FAULTS = """
import resource, sys
if sys.argv[1] == "keep":
    from aoc.serve import keep_freed_memory
    keep_freed_memory()
def frames():  # six frame-sized buffers at once, written, then freed: what a step's copies do
    bufs = [bytearray(1 << 20) for _ in range(6)]
    for b in bufs:
        b[::4096] = bytes(len(b[::4096]))
frames()
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(50):
    frames()
print(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's malloc")
def test_the_server_keeps_freed_frame_buffers_instead_of_faulting_in_new_pages():
    faults = {
        how: int(subprocess.run([sys.executable, "-c", FAULTS, how], capture_output=True, text=True, check=True).stdout)
        for how in ("plain", "keep")
    }
    assert faults["plain"] > 10_000  # without it, every round maps fresh pages (256 per MB)
    assert faults["keep"] < faults["plain"] / 100

"""The live view of ``make serve``: one page, on the server's own port, to watch while a robot runs.

``http://127.0.0.1:8765/`` shows the last view a robot sent (with the crop box), the belief over
the objects, each candidate pose on the view sphere coloured by what the policy expects of it
(with the next pose ringed), and the history of the current object. The page asks for
``state.json`` twice a second and reloads its two pictures when a step arrived.
"""

from __future__ import annotations

import io
import json
import threading

import numpy as np

PAGE = """<!doctype html><html><head><meta charset="utf-8"><title>aoc live view</title>
<style>body{font-family:sans-serif;margin:1em}img{border:1px solid #ccc;max-width:100%}
.row{display:flex;gap:1em;flex-wrap:wrap}.bar{background:#4a7;height:1em}td,th{padding:2px 8px;text-align:left}
</style></head><body data-step="0" data-images-loaded="0/0">
<h1>aoc live view <small id="who"></small></h1>
<p id="status">waiting for a robot's first step</p>
<div class="row"><figure><img id="frame" alt="the last view"><figcaption>the last view and its crop</figcaption>
</figure><figure><img id="sphere" alt="candidates"><figcaption id="sphere-caption">candidate poses</figcaption>
</figure></div>
<h2>Belief</h2><table id="belief"></table>
<h2>This object so far</h2><table id="history"></table>
<script>
let seen = -1;
function loadedCount() {
  const i = [...document.images].filter(x => x.getAttribute("src"));
  document.body.dataset.imagesLoaded = i.filter(x => x.complete && x.naturalWidth > 0).length + "/" + i.length;
}
async function poll() {
  try {
    const s = await (await fetch("state.json", {cache: "no-store"})).json();
    if (s.step !== seen && s.step > 0) {
      seen = s.step;
      document.body.dataset.step = s.step;
      document.getElementById("who").textContent = s.session;
      document.getElementById("status").textContent = s.status;
      for (const id of ["frame", "sphere"]) {
        const img = document.getElementById(id);
        img.onload = img.onerror = loadedCount;
        img.src = id + ".png?step=" + s.step;
      }
      document.getElementById("sphere-caption").textContent = s.sphere_caption;
      document.getElementById("belief").innerHTML = s.belief.map(b =>
        `<tr><td>${b.name}</td><td>${b.p.toFixed(3)}</td>` +
        `<td><div class="bar" style="width:${200 * b.p}px"></div></td></tr>`
      ).join("");
      document.getElementById("history").innerHTML = "<tr><th>view</th><th>decision</th><th>label</th>" +
        "<th>confidence</th><th>ambiguity</th></tr>" + s.history.map((h, k) =>
        `<tr><td>${k + 1}</td><td>${h.kind}${h.repeated ? " (repeated)" : ""}</td><td>${h.label}</td>` +
        `<td>${h.confidence.toFixed(3)}</td><td>${h.ambiguity.toFixed(3)}</td></tr>`).join("");
    }
  } catch (e) { document.getElementById("status").textContent = "server unreachable: " + e; }
  setTimeout(poll, 500);
}
poll();
</script></body></html>
"""


def shown(d, scores: bool = False) -> dict:
    """What the page shows of a decision, as plain data (a step process sends it to the main
    process, which never loads the classifier)."""
    number = lambda v, kind: None if v is None else kind(v)  # numpy scalars do not go into JSON
    out = {"kind": d.kind, "label": number(d.label, str), "repeated": bool(d.repeated)}
    out |= {"next_index": number(d.next_index, int), "confidence": number(d.confidence, float)}
    out["ambiguity"] = float(d.ambiguity)
    if scores:
        out["probs"] = [float(p) for p in d.probs]
        for k in ("expected_gain", "expected_ambiguity"):
            out[k] = None if getattr(d, k) is None else np.asarray(getattr(d, k), float)
    return out


class LiveState:
    """What the page shows: the last step of any session (the newest robot)."""

    def __init__(self):
        self.lock = threading.Lock()
        self.step, self.last = 0, None

    def update(self, session: str, req: dict, cands, decision, steps: list, clf) -> None:
        member = clf.members[decision.group] if getattr(decision, "group", None) else clf
        self.record(
            {
                "session": session,
                "rgb": np.asarray(req["rgb"]),
                "box": None if getattr(member, "last_box", None) is None else np.asarray(member.last_box, float),
                "names": list(member.names),
                "decision": shown(decision, scores=True),
                "steps": [shown(s) for s in steps],
                "centres": None if cands is None else cands.centres,
                "position": req.get("object_position"),
            }
        )

    def record(self, entry: dict) -> None:
        """A step's entry, from :meth:`update` here or from a step process; its ``rgb`` may be a
        function that decodes the frame when a browser asks for it."""
        with self.lock:
            self.step += 1
            self.last = entry

    def entry(self, with_rgb: bool = True) -> dict | None:
        """The last step's entry (without the frame: what a step process sends the main one)."""
        with self.lock:
            last = None if self.last is None else dict(self.last)
        if last is not None and not with_rgb:
            last.pop("rgb")
        return last

    def state(self) -> dict:
        with self.lock:
            last, step = self.last, self.step
        if last is None:
            return {"step": 0}
        d = last["decision"]
        kind = f"move to candidate {d['next_index']}" if d["kind"] == "move" else f"classify: {d['label']}"
        score = "expected gain" if d["expected_gain"] is not None else "expected ambiguity"
        return {
            "step": step,
            "session": f"session {last['session']}",
            "status": f"{kind} (confidence {d['confidence']:.3f}, ambiguity {d['ambiguity']:.3f})",
            "belief": [{"name": n, "p": p} for n, p in zip(last["names"], d["probs"])],
            "history": last["steps"],
            "sphere_caption": f"candidate poses by azimuth and elevation, coloured by {score}; ring: the next pose",
        }

    def frame_png(self) -> bytes:
        from PIL import Image, ImageDraw

        with self.lock:
            last = self.last
        blank = _png(Image.new("RGB", (320, 240), (40, 40, 40)))
        if last is None:
            return blank
        try:
            rgb = last["rgb"]() if callable(last["rgb"]) else last["rgb"]
        except ValueError:  # its client left, and took its shared memory along
            return blank
        im = Image.fromarray(np.ascontiguousarray(rgb[..., :3]).astype(np.uint8))
        if last["box"] is not None:
            ImageDraw.Draw(im).rectangle([float(v) for v in last["box"]], outline=(255, 60, 60), width=3)
        im.thumbnail((480, 480))
        return _png(im)

    def sphere_png(self) -> bytes:
        """Each candidate at (azimuth, elevation) about the object, coloured from low (blue) to high (yellow)."""
        from PIL import Image, ImageDraw

        w, h, pad = 480, 180, 12
        im = Image.new("RGB", (w + 2 * pad, h + 2 * pad), (255, 255, 255))
        with self.lock:
            last = self.last
        if last is None or last["centres"] is None or last["position"] is None:
            return _png(im)
        d = last["decision"]
        v = last["centres"] - np.asarray(last["position"], float)
        az = np.degrees(np.arctan2(v[:, 1], v[:, 0])) % 360
        el = np.degrees(np.arcsin(np.clip(v[:, 2] / np.linalg.norm(v, axis=1), -1, 1)))
        score = d["expected_gain"] if d["expected_gain"] is not None else d["expected_ambiguity"]
        score = np.zeros(len(v)) if score is None else np.nan_to_num(np.asarray(score, float), posinf=0, neginf=0)
        t = (score - score.min()) / max(float(np.ptp(score)), 1e-12)
        draw = ImageDraw.Draw(im)
        draw.rectangle([pad, pad, pad + w, pad + h], outline=(180, 180, 180))
        xy = np.stack([pad + az / 360 * w, pad + (90 - el) / 180 * h], 1)
        for (x, y), c in zip(xy, t):
            colour = (int(40 + 215 * c), int(60 + 160 * c), int(200 - 170 * c))
            draw.ellipse([x - 4, y - 4, x + 4, y + 4], fill=colour)
        if d["next_index"] is not None:
            x, y = xy[d["next_index"]]
            draw.ellipse([x - 8, y - 8, x + 8, y + 8], outline=(220, 0, 0), width=2)
        return _png(im)


def _png(im) -> bytes:
    buf = io.BytesIO()
    im.save(buf, format="PNG")
    return buf.getvalue()


def respond(live: LiveState, connection, request):
    """The HTTP answer to a browser's request on the server's port."""
    from websockets.datastructures import Headers
    from websockets.http11 import Response

    path = request.path.split("?")[0]
    routes = {
        "/": ("text/html; charset=utf-8", lambda: PAGE.encode()),
        "/state.json": ("application/json", lambda: json.dumps(live.state()).encode()),
        "/frame.png": ("image/png", live.frame_png),
        "/sphere.png": ("image/png", live.sphere_png),
    }
    if path not in routes:
        return connection.respond(404, "not here: the live view is at /, the classifier at ws://\n")
    kind, body = routes[path]
    data = body()
    headers = Headers([("Content-Type", kind), ("Content-Length", str(len(data))), ("Cache-Control", "no-store")])
    return Response(200, "OK", headers, data)

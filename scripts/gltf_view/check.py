"""Play an exported ``.glb`` in a real viewer: three.js in headless Chromium.

    .venv/bin/python scripts/gltf_view/check.py AVATAR.glb --clip walk_in_place --frame 0 --frame 30 --out DIR

For each keyframe of the clip (index or name) the page ``view.html`` sets three.js's
AnimationMixer to that keyframe's time, and this script writes ``DIR/frame_K.png`` (the
rendered frame, front view) and ``DIR/frame_K.json`` (``vertices``: three.js's skinned and
morphed vertex positions, world frame, metres, in the file's vertex order), then prints the
max and mean distance in mm to :func:`core.export.gltf.read_posed_vertices`, our own evaluation of
the same file. ``--camera X,Y,Z,FOV`` renders from a fixed camera (world metres, looking along −z,
y up, vertical field of view in degrees) instead of one framed on the mesh, and ``--unlit`` shows
the material's base colour texture without light (both for comparing colours with our own render).
Exit code 0 when every frame is within ``--tolerance-mm``, 1 when one is not, 2 when the viewer
cannot run (no Chromium, ``npm ci`` not run here, page error, time-out).

Needs Debian's ``chromium`` and ``npm ci`` in this folder (see scripts/setup.sh dev). Nothing
is fetched from the network: a local HTTP server on 127.0.0.1 serves the page, three.js from
``node_modules`` and the file; the page posts its results back to it.
"""

from __future__ import annotations

import argparse
import base64
import contextlib
import http.server
import json
import os
import queue
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
CHROMIUM_NAMES = ("chromium", "chromium-browser", "google-chrome")
CONTENT_TYPES = {".html": "text/html", ".js": "text/javascript", ".glb": "model/gltf-binary"}
EXIT_MISMATCH, EXIT_VIEWER = 1, 2
START_TRIES = 3
"""Chromium launches tried: a launch now and then never opens its first tab (no GPU process, no
renderer, no request to our server, idle for good), more often on a loaded machine."""
START_WAIT_S = 120.0
"""Seconds a launch may take to ask for the page before it is taken for such a dead start."""


class ViewerError(Exception):
    """The headless viewer could not run or the page failed; the message says why."""


def find_chromium() -> str | None:
    """Path of a Chromium executable, or None."""
    return next((path for path in map(shutil.which, CHROMIUM_NAMES) if path), None)


def viewer_missing() -> str | None:
    """Why the viewer cannot run here (a sentence), or None when it can."""
    if find_chromium() is None:
        return "Chromium is not installed (Debian: apt-get install chromium)"
    if not (HERE / "node_modules" / "three" / "build" / "three.module.js").exists():
        return f"three.js is not installed (run `npm ci` in {HERE})"
    return None


def _handler(glb: Path, results: queue.Queue, asked: threading.Event | None = None):
    """A request handler serving this folder and the model, and taking the page's posts;
    ``asked`` is set on the first request (the browser's tab is alive)."""

    class Handler(http.server.BaseHTTPRequestHandler):
        def do_GET(self) -> None:  # noqa: N802 (http.server's naming)
            if asked is not None:
                asked.set()
            name = self.path.split("?", 1)[0].lstrip("/") or "view.html"
            # Not resolved: node_modules may be a link out of this folder (a git worktree's).
            file = glb if name == "model.glb" else HERE / name
            if file != glb and (".." in Path(name).parts or not file.is_file()):
                self.send_error(404)
                return
            data = file.read_bytes()
            self.send_response(200)
            self.send_header("Content-Type", CONTENT_TYPES.get(file.suffix, "application/octet-stream"))
            self.send_header("Content-Length", str(len(data)))
            self.end_headers()
            self.wfile.write(data)

        def do_POST(self) -> None:  # noqa: N802
            body = self.rfile.read(int(self.headers["Content-Length"]))
            results.put((self.path, json.loads(body)))
            self.send_response(204)
            self.end_headers()

        def log_message(self, *args) -> None:
            pass

    return Handler


def view_frames(glb: str | Path, clip: str, frames: list[int], timeout_s: float = 1800.0,
                size: tuple[int, int] = (480, 640), camera: str | None = None, unlit: bool = False) -> list[dict]:
    """Render keyframes ``frames`` of animation ``clip`` in headless Chromium (``size`` width, height;
    ``camera`` "x,y,z,fov" and ``unlit`` as the module doc says).

    Returns one dict per frame: ``vertices`` (V, 3) float64 metres, ``png`` bytes,
    ``time`` seconds, ``morph_influences`` (T,). Raises :class:`ViewerError`.
    """
    reason = viewer_missing()
    if reason:
        raise ViewerError(reason)
    results: queue.Queue = queue.Queue()
    asked = threading.Event()
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), _handler(Path(glb).resolve(), results, asked))
    threading.Thread(target=server.serve_forever, daemon=True).start()
    url = (f"http://127.0.0.1:{server.server_address[1]}/view.html?clip={clip}"
           f"&frames={','.join(map(str, frames))}&width={size[0]}&height={size[1]}"
           + (f"&camera={camera}" if camera else "") + ("&unlit=1" if unlit else ""))
    try:
        for _ in range(START_TRIES):
            # Chromium's helper processes may still write to the profile as it closes: its
            # process group is stopped first, and a file left behind is not an error.
            with tempfile.TemporaryDirectory(prefix="gltf-view-", ignore_cleanup_errors=True) as profile:
                log = Path(profile) / "chromium.log"
                with log.open("wb") as log_file:
                    browser = subprocess.Popen(_chromium_command(url, profile, size), stdout=log_file, stderr=log_file,
                                               start_new_session=True)
                try:
                    if _started(asked, browser):
                        return _collect(results, len(frames), timeout_s, log, browser)
                finally:
                    _stop(browser)
        raise ViewerError(f"Chromium started {START_TRIES} times without opening the page")
    finally:
        server.shutdown()
        server.server_close()


def _stop(browser: subprocess.Popen) -> None:
    """Stop the browser and every process it started (its own session's group)."""
    with contextlib.suppress(ProcessLookupError):
        os.killpg(browser.pid, signal.SIGTERM)
    try:
        browser.wait(timeout=10)
    except subprocess.TimeoutExpired:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(browser.pid, signal.SIGKILL)
        browser.wait(timeout=10)


def _started(asked: threading.Event, browser: subprocess.Popen) -> bool:
    """Whether the browser asked for the page within :data:`START_WAIT_S` (or exited, which
    :func:`_collect` reports); False for a launch that hangs before its first tab."""
    waited = 0.0
    while not asked.wait(1.0):
        waited += 1.0
        if browser.poll() is not None:
            return True
        if waited >= START_WAIT_S:
            return False
    return True


def _chromium_command(url: str, profile: str, size: tuple[int, int]) -> list[str]:
    """Headless Chromium with WebGL on SwiftShader (a CPU renderer), no network but localhost."""
    return [find_chromium(), "--headless=new", "--no-sandbox", "--use-angle=swiftshader",
            "--enable-unsafe-swiftshader", "--ignore-gpu-blocklist", f"--user-data-dir={profile}",
            "--no-first-run", "--no-default-browser-check", "--disable-extensions",
            "--disable-background-networking", "--disable-component-update",
            f"--window-size={size[0]},{size[1]}", url]


def _collect(results: queue.Queue, count: int, timeout_s: float, log: Path, browser: subprocess.Popen) -> list[dict]:
    """The page's ``/result`` posts until ``/done``; raises ViewerError on ``/error``, when Chromium
    exits without answering, or when the page says nothing for ``timeout_s`` (a hang: a slow,
    loaded machine only takes longer)."""
    frames = []
    waited = 0.0
    while True:
        try:
            path, body = results.get(timeout=1.0)
            waited = 0.0
        except queue.Empty:
            waited += 1.0
            if browser.poll() is None and waited < timeout_s:
                continue
            tail = log.read_text(errors="replace")[-2000:]
            why = f"Chromium exited ({browser.returncode})" if browser.poll() is not None else \
                f"the viewer page did not answer within {timeout_s:.0f} s"
            raise ViewerError(f"{why}; Chromium said:\n{tail}") from None
        if path == "/error":
            raise ViewerError(f"the viewer page failed: {body['message']}")
        if path == "/done":
            if len(frames) != count:
                raise ViewerError(f"the viewer returned {len(frames)} frames, expected {count}")
            return frames
        frames.append({"frame": body["frame"], "time": body["time"],
                       "vertices": np.asarray(body["vertices"], dtype=np.float64).reshape(-1, 3),
                       "morph_influences": np.asarray(body["morphInfluences"]),
                       "png": base64.b64decode(body["png"].split(",", 1)[1])})


def write_frame(result: dict, out: Path) -> None:
    """``out/frame_K.png`` and ``out/frame_K.json`` of one viewed frame."""
    stem = out / f"frame_{result['frame']}"
    stem.with_suffix(".png").write_bytes(result["png"])
    payload = {"frame": result["frame"], "time": result["time"], "vertices": result["vertices"].tolist(),
               "morph_influences": result["morph_influences"].tolist()}
    stem.with_suffix(".json").write_text(json.dumps(payload))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("glb", type=Path)
    parser.add_argument("--clip", default="0", help="animation index or name")
    parser.add_argument("--frame", type=int, action="append", help="keyframe index (repeatable; default 0)")
    parser.add_argument("--out", type=Path, default=Path("gltf_view_out"))
    parser.add_argument("--tolerance-mm", type=float, default=1.0)
    parser.add_argument("--timeout", type=float, default=1800.0, help="seconds the page may stay silent (a hang)")
    parser.add_argument("--size", default="480,640", help="WIDTH,HEIGHT of the rendered frames, pixels")
    parser.add_argument("--camera", help="X,Y,Z,FOV: a fixed camera (world metres, looking along -z; degrees)")
    parser.add_argument("--unlit", action="store_true", help="the base colour texture as it is, no light")
    args = parser.parse_args(argv)
    frames = args.frame or [0]
    width, height = (int(value) for value in args.size.split(","))
    try:
        viewed = view_frames(args.glb, args.clip, frames, args.timeout, (width, height), args.camera, args.unlit)
    except ViewerError as error:
        print(f"check.py: {error}", file=sys.stderr)
        return EXIT_VIEWER
    from core.export.gltf import read_posed_vertices

    args.out.mkdir(parents=True, exist_ok=True)
    clip = int(args.clip) if args.clip.isdigit() else args.clip
    worst = 0.0
    for result in viewed:
        write_frame(result, args.out)
        ours = read_posed_vertices(args.glb, clip, result["frame"])
        distance_mm = np.linalg.norm(result["vertices"] - ours, axis=1) * 1000
        worst = max(worst, float(distance_mm.max()))
        print(f"frame {result['frame']} (t = {result['time']:.3f} s): three.js vs ours max {distance_mm.max():.4f} mm, "
              f"mean {distance_mm.mean():.4f} mm over {len(ours)} vertices; "
              f"wrote {args.out}/frame_{result['frame']}.png")
    return 0 if worst <= args.tolerance_mm else EXIT_MISMATCH


if __name__ == "__main__":
    sys.exit(main())

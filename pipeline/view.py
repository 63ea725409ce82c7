"""Open recordings in the Rerun viewer: the native viewer, or the web viewer on loopback.

``--web`` serves the ``.rrd`` over HTTP (a small ``http.server`` with an
``Access-Control-Allow-Origin`` header, bound to 127.0.0.1) and starts ``rerun
--serve-web --bind 127.0.0.1`` pointed at its URL: serving the file through the viewer's
own gRPC server keeps a core busy even with no client.  The viewer runs in its own process
group so stopping it also stops the binary the ``rerun`` wrapper starts.
"""

import functools
import http.server
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.parse
from pathlib import Path

from uavfusion.frames import UavfusionError


def rerun_binary():
    exe = shutil.which("rerun") or str(Path(sys.executable).with_name("rerun"))
    if not Path(exe).exists():
        raise UavfusionError("the `rerun` viewer is not installed (pip install rerun-sdk)")
    return exe


def has_display():
    if sys.platform in ("darwin", "win32"):
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def find_recording(store, target, seed=None, filter_=None):
    """A recording path from a file path or a trajectory id (+ seed and filter prefix)."""
    p = Path(target)
    if p.suffix == ".rrd":
        if not p.is_file():
            raise UavfusionError(f"{p}: no such recording")
        return p
    traj_id = store.resolve(target)
    d = store.root / "recordings" / f"trajectory={traj_id}"
    seed = 0 if seed is None else seed
    files = sorted((d / f"seed={seed}").glob("*.rrd")) if d.is_dir() else []
    if filter_:
        files = [f for f in files if f.stem.startswith(f"filter={filter_}")]
    if not files:
        raise UavfusionError(f"no recording for {traj_id} seed {seed}"
                             f"{' filter ' + filter_ if filter_ else ''}; make one with "
                             f"`uavfusion fuse {traj_id} --seed {seed} --filter ekf --rrd`")
    if len(files) > 1:
        raise UavfusionError(f"several recordings for {traj_id} seed {seed}: "
                             f"{', '.join(f.stem for f in files)}; choose with --filter")
    return files[0]


def viewer_command(path):
    return [rerun_binary(), str(path)]


class _CorsHandler(http.server.SimpleHTTPRequestHandler):
    def end_headers(self):
        self.send_header("Access-Control-Allow-Origin", "*")
        super().end_headers()

    def log_message(self, *args):
        pass


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class WebViewer:
    """The recording on an HTTP server and the Rerun web viewer, both on 127.0.0.1."""

    def __init__(self, path, web_port=0, grpc_port=0):
        path = Path(path).resolve()
        handler = functools.partial(_CorsHandler, directory=str(path.parent))
        self.http = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
        threading.Thread(target=self.http.serve_forever, daemon=True).start()
        file_url = f"http://127.0.0.1:{self.http.server_address[1]}/{path.name}"
        self.web_port = web_port or _free_port()
        grpc_port = grpc_port or _free_port()
        self.proc = subprocess.Popen(
            [rerun_binary(), "--serve-web", "--bind", "127.0.0.1", "--web-viewer-port",
             str(self.web_port), "--port", str(grpc_port), file_url],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
        self.url = (f"http://127.0.0.1:{self.web_port}/?url="
                    f"{urllib.parse.quote(file_url, safe='')}&renderer=webgl")

    def wait_ready(self, timeout=30.0):
        t0 = time.monotonic()
        while time.monotonic() - t0 < timeout:
            if self.proc.poll() is not None:
                raise UavfusionError("the Rerun web viewer exited at start")
            try:
                with socket.create_connection(("127.0.0.1", self.web_port), timeout=0.5):
                    return True
            except OSError:
                time.sleep(0.2)
        return False

    def stop(self):
        try:
            os.killpg(self.proc.pid, signal.SIGTERM)
        except ProcessLookupError:
            pass
        self.proc.wait(timeout=10)
        self.http.shutdown()
        self.http.server_close()

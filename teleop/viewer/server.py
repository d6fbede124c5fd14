"""The meshcat server: a child process taking ZeroMQ commands and serving the web page and its websocket."""

from __future__ import annotations

import atexit
import contextlib
import io
import queue
import subprocess
import sys
import threading
import time

from device.errors import PalpateError
from teleop.transport.session import free_port
from teleop.viewer.style import meshcat_geometry


class MeshcatServer:
    """A meshcat server (ZeroMQ commands in, web page and websocket out) as a child process.

    Parameters
    ----------
    zmq_url : str, optional
        ``tcp://127.0.0.1:PORT`` (default: a free loopback port).
    timeout : float
        Seconds to wait for the server to start.

    Use as a context manager, or call :meth:`close`; the child runs in its own
    process group and is terminated (then killed) on close and at exit.
    """

    def __init__(self, zmq_url: str | None = None, timeout: float = 20.0) -> None:
        self.zmq_url = zmq_url or f"tcp://127.0.0.1:{free_port()}"
        self.web_url: str | None = None
        self._vis = None
        self.proc = subprocess.Popen(
            [sys.executable, "-u", "-m", "meshcat.servers.zmqserver", "--zmq-url", self.zmq_url],
            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, stdin=subprocess.DEVNULL, start_new_session=True)
        atexit.register(self.close)
        lines: queue.SimpleQueue = queue.SimpleQueue()

        def pump() -> None:  # read the URLs, then keep draining so the child never blocks on a full pipe
            for raw in self.proc.stdout:
                lines.put(raw.decode("utf-8", "replace").strip())
            lines.put(None)

        threading.Thread(target=pump, name="meshcat-stdout", daemon=True).start()
        deadline = time.monotonic() + timeout
        try:
            while self.web_url is None:
                try:
                    line = lines.get(timeout=max(0.01, deadline - time.monotonic()))
                except queue.Empty:
                    raise PalpateError(f"the meshcat server did not start within {timeout:g} s") from None
                if line is None:
                    raise PalpateError(f"the meshcat server exited at start (code {self.proc.wait()}); "
                                       f"is the 'meshcat' package installed in {sys.executable}?")
                if line.startswith("web_url="):
                    self.web_url = line.split("=", 1)[1]
        except BaseException:
            self.close()
            raise

    def visualizer(self, timeout: float = 5.0):
        """A meshcat.Visualizer connected to this server (replies time out after ``timeout`` s)."""
        if self._vis is None:
            import zmq

            meshcat_geometry()   # imports meshcat quietly
            import meshcat

            with contextlib.redirect_stdout(io.StringIO()):  # meshcat prints the URL itself
                vis = meshcat.Visualizer(zmq_url=self.zmq_url)
            vis.window.zmq_socket.setsockopt(zmq.RCVTIMEO, int(timeout * 1000))
            vis.window.zmq_socket.setsockopt(zmq.LINGER, 0)
            self._vis = vis
        return self._vis

    def close(self) -> None:
        if self._vis is not None:
            with contextlib.suppress(Exception):
                self._vis.window.zmq_socket.close(linger=0)
            self._vis = None
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=3.0)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=3.0)
        if self.proc.stdout is not None:
            with contextlib.suppress(Exception):
                self.proc.stdout.close()

    def __enter__(self):
        return self

    def __exit__(self, *_):
        self.close()

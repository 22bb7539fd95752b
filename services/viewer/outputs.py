"""Where the viewer's Rerun recording goes: a native viewer, the web viewer (served headless), an .rrd file.

The web viewer runs as a child process (`rerun --serve-web`: its HTTP page plus the gRPC proxy the
recording streams to), so it can be stopped cleanly and its buffering costs this process nothing.
"""

from __future__ import annotations

import logging
import os
import socket
import subprocess
import time
import urllib.error
import urllib.request
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import quote

import rerun as rr
import rerun.blueprint as rrb

log = logging.getLogger(__name__)

VIEWER_MODES = ("auto", "native", "web", "none")


class ViewerStartError(OSError):
    """The viewer could not be started (port in use, binary missing, child exited)."""


def rerun_executable() -> str:
    """The `rerun` binary of the installed rerun-sdk (or `RERUN_CLI_PATH`)."""
    if os.environ.get("RERUN_CLI_PATH"):
        return os.environ["RERUN_CLI_PATH"]
    import rerun_cli

    path = Path(rerun_cli.__file__).parent / "rerun"
    if not path.exists():
        raise ViewerStartError(f"the rerun viewer binary is missing at {path} (reinstall rerun-sdk)")
    return str(path)


def has_display(env: dict[str, str] | None = None) -> bool:
    env = dict(os.environ if env is None else env)
    return bool(env.get("DISPLAY") or env.get("WAYLAND_DISPLAY"))


def _port_open(host: str, port: int) -> bool:
    try:
        with socket.create_connection((host, port), timeout=0.2):
            return True
    except OSError:
        return False


class WebViewer:
    """The Rerun web viewer and its gRPC proxy in a child process; `start()`, then `stop()` (or `with`)."""

    def __init__(self, bind: str = "127.0.0.1", web_port: int = 9090, grpc_port: int = 9876,
                 memory_limit: str = "1GiB") -> None:
        self.bind = bind
        self.web_port = web_port
        self.grpc_port = grpc_port
        self.memory_limit = memory_limit
        self.proc: subprocess.Popen[bytes] | None = None

    @property
    def host(self) -> str:
        """The host a browser reaches the viewer at (this machine's name when bound to all interfaces)."""
        return socket.gethostname() if self.bind in ("0.0.0.0", "::") else self.bind  # noqa: S104

    @property
    def grpc_url(self) -> str:
        """Where the recording streams to (from this machine)."""
        local = "127.0.0.1" if self.bind in ("0.0.0.0", "::") else self.bind  # noqa: S104
        return f"rerun+http://{local}:{self.grpc_port}/proxy"

    @property
    def url(self) -> str:
        """The page to open in a browser; it connects the viewer to the proxy."""
        proxy = f"rerun+http://{self.host}:{self.grpc_port}/proxy"
        return f"http://{self.host}:{self.web_port}/?url={quote(proxy, safe='')}"

    def start(self, timeout: float = 30.0) -> None:
        """Start the child and wait until both its ports answer; ViewerStartError (with its output) if not."""
        for port in (self.web_port, self.grpc_port):
            if _port_open(self.bind if self.bind not in ("0.0.0.0", "::") else "127.0.0.1", port):  # noqa: S104
                raise ViewerStartError(f"port {port} is in use: choose another with --web-port/--grpc-port")
        cmd = [rerun_executable(), "--serve-web", "--bind", self.bind, "--port", str(self.grpc_port),
               "--web-viewer-port", str(self.web_port), "--server-memory-limit", self.memory_limit]
        self.proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                     stderr=subprocess.PIPE)
        local = "127.0.0.1" if self.bind in ("0.0.0.0", "::") else self.bind  # noqa: S104
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if self.proc.poll() is not None:
                err = self.proc.stderr.read().decode("utf-8", "replace") if self.proc.stderr else ""
                self.proc = None
                raise ViewerStartError(f"the rerun web viewer exited at start: {err.strip()[-500:]}")
            if _port_open(local, self.grpc_port) and self._page_answers(local):
                log.info("web viewer at %s", self.url)
                return
            time.sleep(0.1)
        self.stop()
        raise ViewerStartError(f"the rerun web viewer did not answer on port {self.web_port} "
                               f"within {timeout:g} s")

    def _page_answers(self, host: str) -> bool:
        try:
            with urllib.request.urlopen(f"http://{host}:{self.web_port}/", timeout=1.0) as r:
                return r.status == 200
        except (OSError, urllib.error.URLError):
            return False

    def stop(self) -> None:
        """Terminate the child (kill it if it does not go within 5 s)."""
        proc, self.proc = self.proc, None
        if proc is None:
            return
        if proc.poll() is None:
            proc.terminate()
            try:
                proc.wait(5)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(5)
        if proc.stderr:
            proc.stderr.close()

    def __enter__(self) -> WebViewer:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


def finish_rrd(path: str | Path, blueprint: rrb.Blueprint | None = None, timeout: float = 120.0) -> tuple[int, int]:
    """Rewrite a finished .rrd for loading: its recording compacted (`rerun rrd optimize`: the many small
    chunks a live session logs become one or two per entity, and a browser takes a while for each chunk,
    whatever its size) and, given `blueprint`, that layout as its only one (a viewer loading a file keeps
    the first layout it finds, not the newest). Returns (bytes before, bytes after); on failure the file is
    left as it was and OSError says why."""
    from rerun.chunk import RrdReader

    path = Path(path)
    before = path.stat().st_size
    parts = [path.with_name(path.name + suffix) for suffix in (".recording.rrd", ".layout.rbl", ".finished.rrd")]
    try:
        inputs = [path]
        if blueprint is not None:
            reader = RrdReader(path)
            stores = reader.recordings()
            if len(stores) != 1:
                raise OSError(f"{path} holds {len(stores)} recordings, expected one: not rewritten")
            store = stores[0]
            reader.stream(store=store).write_rrd(parts[0], application_id=store.application_id,
                                                 recording_id=store.recording_id)
            blueprint.save(store.application_id, parts[1])
            inputs = parts[:2]
        done = subprocess.run([rerun_executable(), "rrd", "optimize", *map(str, inputs), "-o", str(parts[2])],
                              stdin=subprocess.DEVNULL, capture_output=True, timeout=timeout, check=False)
        if done.returncode != 0 or not parts[2].exists():
            err = done.stderr.decode("utf-8", "replace").strip()[-300:]
            raise OSError(f"rerun rrd optimize {path} exited with code {done.returncode}: {err}")
        os.replace(parts[2], path)
    except subprocess.TimeoutExpired:
        raise OSError(f"rerun rrd optimize {path} took over {timeout:g} s") from None
    except (ValueError, RuntimeError) as e:  # what the rerun reader raises on a file it cannot read
        raise OSError(f"could not read {path} back: {e}") from None
    finally:
        for part in parts:
            part.unlink(missing_ok=True)
    return before, path.stat().st_size


@dataclass
class Outputs:
    """What a recording was connected to; `close()` finishes (and compacts) the file and stops a web viewer."""

    rec: rr.RecordingStream
    description: list[str]
    web: WebViewer | None = None
    save: Path | None = None

    def close(self, blueprint: rrb.Blueprint | None = None) -> None:
        """Flush and disconnect; the saved file is then rewritten with `blueprint` (the final layout) as its
        only one, and compacted (`finish_rrd`)."""
        try:
            self.rec.flush(timeout_sec=10.0)
        except Exception:  # a viewer that went away must not stop the file from being finished
            log.warning("flushing the recording failed", exc_info=True)
        self.rec.disconnect()
        if self.web is not None:
            self.web.stop()
        if self.save is not None and self.save.exists():
            try:
                before, after = finish_rrd(self.save, blueprint)
                log.info("compacted %s: %d -> %d bytes", self.save, before, after)
            except OSError as e:  # the uncompacted file is complete: it loads, only slower
                log.warning("%s is complete but not compacted (a browser loads it slower): %s", self.save, e)


def connect(rec: rr.RecordingStream, blueprint: rrb.Blueprint, *, viewer: str = "auto",
            save: str | Path | None = None, bind: str = "127.0.0.1", web_port: int = 9090,
            grpc_port: int = 9876) -> Outputs:
    """Connect `rec` to a native viewer (with a display), the web viewer (without), and/or an .rrd file.

    `viewer` is one of VIEWER_MODES; "auto" picks native when DISPLAY/WAYLAND_DISPLAY is set. ValueError
    when there is nowhere to log to (viewer "none" and no file): Rerun would buffer everything in memory.
    """
    if viewer not in VIEWER_MODES:
        raise ValueError(f"viewer must be one of {', '.join(VIEWER_MODES)}, not {viewer!r}")
    if viewer == "auto":
        viewer = "native" if has_display() else "web"
    if viewer == "none" and save is None:
        raise ValueError("nothing to log to: give --save FILE or a viewer (--viewer native/web)")
    sinks: list[rr.GrpcSink | rr.FileSink] = []
    description: list[str] = []
    web = None
    if viewer == "native":
        rec.spawn(port=grpc_port, connect=False, hide_welcome_screen=True)
        sinks.append(rr.GrpcSink(f"rerun+http://127.0.0.1:{grpc_port}/proxy"))
        description.append(f"native viewer (port {grpc_port})")
    elif viewer == "web":
        web = WebViewer(bind, web_port, grpc_port)
        web.start()
        sinks.append(rr.GrpcSink(web.grpc_url))
        description.append(f"web viewer {web.url}")
    if save is not None:
        path = Path(save)
        if path.suffix != ".rrd":
            raise ValueError(f"--save wants an .rrd file, got {path}")
        if not path.parent.is_dir():
            raise ValueError(f"cannot save to {path}: folder {path.parent} does not exist")
        sinks.append(rr.FileSink(path))
        description.append(f"file {path}")
    try:
        rec.set_sinks(*sinks)
        rec.send_blueprint(blueprint)  # once: each copy is some 50 chunks for a browser to load
    except Exception:
        if web is not None:
            web.stop()
        raise
    return Outputs(rec, description, web, Path(save) if save is not None else None)

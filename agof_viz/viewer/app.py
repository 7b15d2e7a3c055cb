"""The viewer app: a viser server with the arm scene and the control panel, fed from a :class:`Pipeline`.

A push loop reads the pipeline's latest frame at most 60 times a second and applies it to the scene
inside ``server.atomic()`` (both segments change in the same frame), only when it is new; the panel's
texts are refreshed 10 times a second from a snapshot, the plots 4 times from the pipeline's history.
Nothing here waits on a port: the pipeline and the sources run in their own threads. The server can bind
before there is a pipeline (``ViewerApp(None)``, then :meth:`ViewerApp.attach`): on a first start the page
is served at once and says that the filter is being prepared while numba compiles it.
"""

from __future__ import annotations

import contextlib
import errno
import io
import socket
import threading
import time
from pathlib import Path
from typing import TYPE_CHECKING

import viser

if TYPE_CHECKING:  # the panel, the scene and the pipeline are imported when a pipeline is attached, so a
    # first start serves its "preparing" page within a second or two of the command
    from viser._gui_handles import GuiModalHandle  # not exported by viser

    from agof_viz.pipeline import Pipeline
    from agof_viz.viewer.panels import ControlPanel
    from agof_viz.viewer.scene import ArmScene

ASSETS = Path(__file__).resolve().parents[2] / "assets"
FRAME_PERIOD = 1.0 / 60.0
PANEL_PERIOD = 0.1


class PortInUseError(OSError):
    """The requested HTTP port is taken (viser would silently move to another one)."""


def check_port_free(host: str, port: int) -> None:
    """Fail with a clear message if another program listens on ``host:port``. ``SO_REUSEADDR`` as servers
    set it: the closed connections of a viewer stopped a moment ago (TIME_WAIT) do not count as in use."""
    with socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            sock.bind((host, port))
        except OSError as exc:
            if exc.errno in (errno.EADDRINUSE, errno.EACCES):
                raise PortInUseError(f"port {port} on {host} is already in use: close the other program or "
                                     "choose another with --http-port") from exc
            raise


class ViewerApp:
    """The running viewer: ``app.url`` to open in a browser, ``app.close()`` to stop."""

    scene: ArmScene
    panel: ControlPanel
    """Both made by :meth:`attach`."""

    def __init__(self, pipeline: Pipeline | None, host: str = "127.0.0.1", port: int = 8080,
                 assets: Path = ASSETS, notice: str = "preparing the filter") -> None:
        """The folders it reads and writes are the pipeline's (``pipeline.recordings``, its calibrations).
        Without a pipeline the server binds at once and the page shows ``notice`` (what it waits for), until
        :meth:`attach` brings the scene and the panel."""
        if port != 0:
            check_port_free(host, port)
        with contextlib.redirect_stdout(io.StringIO()):  # viser prints its own banner: one URL is ours
            self.server = viser.ViserServer(host=host, port=port, label="agof-viz", verbose=False)
        actual = self.server.get_port()
        if port != 0 and actual != port:  # viser moved on its own: refuse rather than surprise the user
            self.server.stop()
            raise PortInUseError(f"port {port} on {host} is already in use (viser chose {actual}); "
                                 "choose another with --http-port")
        self.host, self.port = host, actual
        self.assets = assets
        # A wide panel: plots wide enough to read, labels with their units on one line; no share button
        # (the viewer is local unless the user asks for more).
        self.server.gui.configure_theme(control_width="large", show_share_button=False)
        self.pipeline: Pipeline | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._push, name="viewer push", daemon=True)
        self.frames = 0
        self._preparing: tuple[GuiModalHandle, viser.GuiMarkdownHandle] | None = None
        self.notice = ""
        """What the page says while it waits for the pipeline ('' once attached)."""
        if pipeline is None:
            self._show_preparing(notice)
        else:
            self.attach(pipeline)

    @property
    def preparing(self) -> bool:
        """The page shows the "preparing the filter" state (no pipeline attached yet)."""
        return self.pipeline is None

    def _show_preparing(self, notice: str) -> None:
        """A modal over the page and the same line in the panel (a browser that connects later gets both)."""
        title = notice[:1].upper() + notice[1:]
        text = (f"**{title}…** On a fresh install numba compiles the filter's kernels once; later starts "
                "take a second or two. The source opens when the filter is ready, so no sample is lost; this "
                "page fills in by itself.")
        gui = self.server.gui
        modal = gui.add_modal(title)
        with modal:
            gui.add_markdown(text)
        self.notice = title
        self._preparing = (modal, gui.add_markdown(text))

    def attach(self, pipeline: Pipeline) -> None:
        """Show ``pipeline``: the arm scene, the control panel and the push loop (once)."""
        if self.pipeline is not None:
            raise RuntimeError("the viewer already shows a pipeline")
        from agof_viz.viewer.panels import ControlPanel
        from agof_viz.viewer.scene import ArmScene

        self.pipeline = pipeline
        limb = pipeline.limb
        self.scene = ArmScene(self.server, self.assets, {"upper_arm": limb.upper_arm_length,
                                                         "forearm": limb.forearm_length,
                                                         "hand": limb.hand_length})
        self.panel = ControlPanel(self.server, pipeline)
        gui = self.server.gui
        with self.panel.live_tab, gui.add_folder("View"):  # the scene's own state, not the pipeline's
            self.show_truth = gui.add_checkbox("Show truth (magenta wire)", True,
                                               hint="the reference orientation where the source has one "
                                                    "(simulator, BROAD): the arm, or one sensor's board")
            self.show_compare = gui.add_checkbox("Show A/B comparison (teal wire)", True,
                                                 hint="the second filter of Tune → A/B comparison")
        self.server.on_client_connect(self._name_tab)
        self.show_truth.on_update(self._show_truth)
        self.show_compare.on_update(self._show_compare)
        if self._preparing is not None:
            modal, line = self._preparing
            modal.close()
            line.remove()
            self._preparing, self.notice = None, ""
        self._thread.start()

    def _name_tab(self, client: viser.ClientHandle) -> None:
        """Each browser tab shows its own number, above the panel's tabs: the answers to a change say
        which tab made it ("set from browser tab 2"), and all tabs share one panel."""
        n = client.client_id
        client.gui.add_markdown(f"This is **browser tab {n}**: changes made here say “set from browser tab "
                                f"{n}”.", order=self.panel.tabs.order - 1)

    def _show_truth(self, _event: viser.GuiEvent) -> None:
        self.scene.ghost_visible = bool(self.show_truth.value)

    def _show_compare(self, _event: viser.GuiEvent) -> None:
        self.scene.compare_visible = bool(self.show_compare.value)

    @property
    def url(self) -> str:
        host = "localhost" if self.host in ("127.0.0.1", "::1") else self.host
        return f"http://{host}:{self.port}"

    def _push(self) -> None:
        """The scene from the pipeline's frame at ≤ 60 Hz, only when it is new; the panels from a snapshot
        without history at 10 Hz (the plots fetch the history themselves); nothing while no browser is
        connected."""
        pipeline = self.pipeline
        assert pipeline is not None  # started by attach()
        last_panel = -PANEL_PERIOD
        shown = -1
        while not self._stop.is_set():
            start = time.monotonic()
            if not self.server.get_clients():  # nobody looks: nothing to draw (a new client gets the next)
                shown, last_panel = -1, -PANEL_PERIOD
                self._stop.wait(FRAME_PERIOD)
                continue
            try:
                frame = pipeline.frame()
                if frame.seq != shown:
                    shown = frame.seq
                    with self.server.atomic():
                        self.scene.update(frame)
                    self.frames += 1
                if start - last_panel >= PANEL_PERIOD:
                    last_panel = start
                    self.panel.refresh(pipeline.snapshot(history=False))
            except Exception as exc:  # the view must keep running; say what went wrong
                pipeline.note(f"viewer error: {type(exc).__name__}: {exc}")
            self._stop.wait(max(0.0, FRAME_PERIOD - (time.monotonic() - start)))

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=5.0)
        with contextlib.redirect_stdout(io.StringIO()):
            self.server.stop()

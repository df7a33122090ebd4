"""The viewer's web application (aiohttp): the page, one websocket per tab, downloads.

Routes (the server binds 127.0.0.1 only; every asset is served from ``static/``):

- ``GET /``: the page; ``GET /static/...``: its script and style sheet.
- ``GET /ws``: the tab's websocket. The server opens a :class:`~.session.Session` for
  it and sends ``{"type": "state", ...}`` (surfaces, pickers, histogram, suggested
  iso-values), then for every image a ``{"type": "frame", ...}`` text message (size,
  samples, times, ``ack``: the id of the last request it reflects) followed by the
  image as a binary message (PNG when refining, JPEG while the camera moves), and
  ``{"type": "error", "message": ...}`` for a refused request. The page sends JSON
  requests (see :meth:`Session.apply`), each with an increasing ``id``.
- ``GET /session/<id>/view.exr``, ``view.png``, ``view.xml``: "save image" and
  "export scene" of a tab's current view.
- ``GET /stats``, only with ``ISOMITSUBA_VIEW_STATS=1`` in the environment (it turns on
  Dr.Jit's kernel history): JIT kernels launched and compiled since the warm-up, the
  server's resident memory (MiB) and open sessions, as JSON (``scripts/bench_viewer.py``).

Refinement passes (samples 2, 3, ...) wait until no request came for
``REFINE_DELAY_S``, so that a slider being dragged finds the render thread free. All
rendering runs on one thread (Dr.Jit's scene objects stay on it); tabs take turns
pass by pass, so several tabs share the two cores without interfering. A request that
fails is reported to its tab and changes nothing; a tab closed mid-render has its
session dropped once the pass in flight ends.
"""

from __future__ import annotations

import asyncio
import errno
import json
import logging
import os
import secrets
import signal
import traceback
import webbrowser
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from aiohttp import WSMsgType, web

from .document import SceneDocument, volume_document
from .session import Session, ViewerError

STATIC = Path(__file__).resolve().parent / "static"
HOST = "127.0.0.1"
DEFAULT_PORT = 8765
# Refinement passes start once no request came for this long (seconds)
REFINE_DELAY_S = 0.15
log = logging.getLogger("isomitsuba.viewer")


def load_source(source: str, iso: float | None = None) -> SceneDocument:
    """The document for ``source``: a Mitsuba scene (``.xml``) with iso-surfaces, or a
    volume file in any format the readers take (or a data-set name such as
    ``brainsmall.den``), in the scene of ``isomitsuba render VOLUME``
    (:func:`~.document.volume_document`).
    ``iso`` sets every surface's iso-value (checked when the scene loads)."""
    from ..data import resolve_data_file

    if not source:
        raise ViewerError("give a volume file or a scene (.xml)")
    path = Path(source)
    if path.suffix.lower() == ".xml":
        if not path.is_file():
            raise FileNotFoundError(f"scene file not found: {path}")
        document = SceneDocument.from_file(path)
        if iso is not None:
            for i in range(len(document.surfaces())):
                document.set_iso(i, iso)
        return document
    return volume_document(path if path.exists() else resolve_data_file(source), iso)


def _message(error: BaseException) -> str:
    from ..cli import _clean_message
    return _clean_message(error) or type(error).__name__


class Viewer:
    """The application: the scene every new tab starts from, and the open sessions."""

    def __init__(self, document: SceneDocument, *, max_spp: int = 64):
        self.document, self.max_spp = document, max_spp
        self.sessions: dict[str, Session] = {}
        self.pool = ThreadPoolExecutor(1, thread_name_prefix="isomitsuba-render")
        self.kernels = {"launched": 0, "compiled": 0}
        self.stats_enabled = os.environ.get("ISOMITSUBA_VIEW_STATS") == "1"

    async def call(self, fn, *args, **kwargs):
        """Run ``fn`` on the render thread."""
        loop = asyncio.get_running_loop()
        return await loop.run_in_executor(self.pool, lambda: fn(*args, **kwargs))

    def app(self) -> web.Application:
        app = web.Application()
        app.router.add_get("/", self.index)
        app.router.add_get("/ws", self.websocket)
        app.router.add_get("/session/{sid}/{name}", self.download)
        app.router.add_static("/static/", STATIC)
        if self.stats_enabled:
            app.router.add_get("/stats", self.stats)
        app.on_shutdown.append(self._shutdown)
        return app

    async def _shutdown(self, app):
        for ws in list(app.get("sockets", ())):
            await ws.close()

    async def index(self, request):
        return web.FileResponse(STATIC / "index.html")

    # ------------------------------------------------------------------ websocket
    async def websocket(self, request):
        ws = web.WebSocketResponse(heartbeat=30, max_msg_size=1 << 20)
        await ws.prepare(request)
        try:
            session = await self.call(Session, self.document, max_spp=self.max_spp)
        except Exception as e:                           # the scene no longer loads
            await ws.send_json({"type": "error", "message": _message(e)})
            await ws.close()
            return ws
        sid = secrets.token_hex(8)
        self.sessions[sid] = session
        inbox, wake = [], asyncio.Event()
        await ws.send_json({"type": "state", "session": sid,
                            **(await self.call(session.state))})
        loop_task = asyncio.create_task(self._render_loop(ws, sid, session, inbox, wake))
        try:
            async for msg in ws:
                if msg.type != WSMsgType.TEXT:
                    continue
                try:
                    request_ = json.loads(msg.data)
                    if not isinstance(request_, dict):
                        raise ValueError("a request must be a JSON object")
                except ValueError as e:
                    await ws.send_json({"type": "error", "message": f"bad request: {e}"})
                    continue
                inbox.append(request_)
                wake.set()
        finally:
            loop_task.cancel()
            try:
                await loop_task
            except asyncio.CancelledError:
                pass
            except Exception:                        # the tab went away mid-send
                log.debug("render loop of %s ended: %s", sid, traceback.format_exc())
            self.sessions.pop(sid, None)
            await self.call(session.close)           # after the pass in flight
        return ws

    def _step(self, session: Session, batch: list) -> tuple[list, bool, object, int]:
        """On the render thread: apply the requests, render one pass."""
        errors, changed, ack = [], False, None
        for request in batch:
            ack = request.get("id", ack)
            try:
                changed |= session.apply(request)
            except ViewerError as e:
                errors.append(str(e))
            except Exception as e:
                log.error("request %r failed:\n%s", request, traceback.format_exc())
                errors.append(f"{request.get('type')}: {_message(e)}")
        frame = None
        if not session.idle:
            try:
                frame = session.render_pass()
            except Exception as e:
                log.error("render failed:\n%s", traceback.format_exc())
                errors.append(f"render failed: {_message(e)}")
                session.max_spp = 0                  # stop until the next request
        return errors, changed, frame, ack

    async def _render_loop(self, ws, sid, session, inbox, wake):
        loop = asyncio.get_running_loop()
        ack, last_request = None, loop.time()
        while not ws.closed:
            if not inbox and session.idle:
                wake.clear()
                await wake.wait()
                continue
            hold = REFINE_DELAY_S - (loop.time() - last_request)
            if not inbox and session.refining and hold > 0:
                # Requests are still coming (a slider being dragged): keep the render
                # thread free for the next one rather than start a refinement pass
                wake.clear()
                try:
                    await asyncio.wait_for(wake.wait(), hold)
                except asyncio.TimeoutError:
                    pass
                continue
            batch = inbox[:]
            del inbox[:]
            if batch:
                last_request = loop.time()
            if batch:
                session.max_spp = self.max_spp        # a request re-arms a stopped one
            errors, changed, frame, last = await self.call(self._step, session, batch)
            ack = last if last is not None else ack
            if ws.closed:
                break
            for message in errors:
                await ws.send_json({"type": "error", "message": message, "ack": ack})
            if changed:
                await ws.send_json({"type": "state", "session": sid,
                                    **(await self.call(session.state))})
            if frame is not None:
                await ws.send_json({"type": "frame", "mime": frame.mime,
                                    "width": frame.width, "height": frame.height,
                                    "spp": frame.spp, "render_ms": frame.render_ms,
                                    "rays_per_s": frame.rays_per_s, "ack": ack})
                await ws.send_bytes(frame.data)

    def _count_kernels(self) -> dict:
        """On the render thread: add the kernels Dr.Jit ran since the last call."""
        import drjit as dr
        for k in dr.kernel_history():
            if k["type"] == dr.KernelType.JIT:
                self.kernels["launched"] += 1
                if not k.get("cache_hit"):
                    self.kernels["compiled"] += 1
                    log.warning("kernel compiled while serving: %d lanes, %s operations",
                                k.get("size", 0), k.get("operation_count", "?"))
        return dict(self.kernels)

    async def stats(self, request):
        kernels = await self.call(self._count_kernels)
        rss = 0.0
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    rss = int(line.split()[1]) / 1024
        return web.json_response({**kernels, "rss_mib": rss, "sessions": len(self.sessions)})

    # ------------------------------------------------------------------ downloads
    async def download(self, request):
        session = self.sessions.get(request.match_info["sid"])
        name = request.match_info["name"]
        if session is None:
            raise web.HTTPNotFound(text="no such session (the tab was closed?)")
        try:
            if name in ("view.exr", "view.png"):
                exr, png = await self.call(session.save_image)
                body, mime = (exr, "image/x-exr") if name == "view.exr" else (png, "image/png")
            elif name == "view.xml":
                text, _ = await self.call(session.export_scene)
                body, mime = text.encode(), "application/xml"
            else:
                raise web.HTTPNotFound(text=f"no download {name!r}")
        except ViewerError as e:
            raise web.HTTPConflict(text=str(e)) from None
        return web.Response(body=body, content_type=mime, headers={
            "Content-Disposition": f'attachment; filename="{name}"'})


# ---------------------------------------------------------------------- entry point
async def _serve(viewer: Viewer, port: int, open_browser: bool, label: str, warm_up):
    runner = web.AppRunner(viewer.app(), access_log=None)
    await runner.setup()
    site = web.TCPSite(runner, HOST, port)
    try:
        await site.start()
    except OSError as e:
        await runner.cleanup()
        if e.errno == errno.EADDRINUSE:
            raise OSError(f"port {port} on {HOST} is in use (another viewer?); choose "
                          f"another with --port, or --port 0 for any free one") from None
        raise
    try:
        await viewer.call(warm_up)
    except BaseException:
        await runner.cleanup()
        raise
    actual = site._server.sockets[0].getsockname()[1]
    url = f"http://{HOST}:{actual}/"
    print(f"isomitsuba: viewing {label} at {url} (Ctrl+C to stop)", flush=True)
    if open_browser:
        webbrowser.open(url)
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        try:
            loop.add_signal_handler(sig, stop.set)
        except (NotImplementedError, RuntimeError):
            pass
    try:
        await stop.wait()
    finally:
        await runner.cleanup()
        viewer.pool.shutdown(wait=True)
    print("isomitsuba: viewer stopped", flush=True)


def main(source: str, *, iso=None, port: int = DEFAULT_PORT, open_browser: bool = True,
         max_spp: int = 64, variant: str = "llvm_ad_rgb") -> int:
    """``isomitsuba view``: bind the port, check that ``source`` loads and render it once
    at every resolution (compiling the kernels), print the URL, serve until Ctrl+C."""
    import isomitsuba
    if not 0 <= port <= 65535:
        raise ValueError(f"--port must be in 0..65535, got {port}")
    if max_spp < 1:
        raise ValueError(f"--max-spp must be at least 1, got {max_spp}")
    isomitsuba.set_variant(variant)
    document = load_source(source, iso)
    viewer = Viewer(document, max_spp=max_spp)

    def warm_up():
        # Load once (bad scenes fail here, on the terminal) and compile the kernels of
        # every resolution the session renders, before any tab connects
        session = Session(document, max_spp=1)
        session.warm_up()
        session.close()
        if viewer.stats_enabled:
            import drjit as dr
            dr.set_flag(dr.JitFlag.KernelHistory, True)
    asyncio.run(_serve(viewer, port, open_browser, source, warm_up))
    return 0

"""The viewer's only contact with viser: a thin adapter (`ViserUI`) behind a small interface that
`softnerf.viewer.app` calls, and `RecordingUI`, the same interface without a browser (tests, benchmarks).

Controls are `Control` objects: `.value` reads the current value and `.set(value)` changes it without
calling the control's callback (the app sets sliders from a configuration without one mesh update per
slider); a user's input calls the callback with the new value. Scene objects are addressed by name
("/model/mesh"); adding one under an existing name replaces it.

Who may connect (`ViserUI`): `check_host` refuses an address this machine cannot listen on before
viser binds; `RequestGate` answers 403 to a request whose Host header, or a WebSocket whose Origin, is
not the served address, and to a WebSocket without the launch's token (docs/viewer.md, "Who can
connect").
"""

from __future__ import annotations

import contextlib
import hmac
import http
import io
import ipaddress
import socket
import sys
import threading
import urllib.parse
from collections.abc import Callable, Iterator, Sequence
from typing import Any

import numpy as np

VISER_MISSING = "softnerf view needs viser: pip install softnerf[viewer]"


def import_viser() -> Any:
    """The viser module, or an ImportError whose message says how to install it."""
    try:
        import viser
    except ImportError as exc:
        raise ImportError(VISER_MISSING) from exc
    return viser


class Control:
    """A GUI control: `value` (float, str, bool, image array, markdown text), `set(value)` (no callback),
    `disabled`, and `user(value)`, which acts as a user's input (sets the value, calls the callback)."""

    def __init__(self, kind: str, label: str, value: Any, callback: Callable[[Any], None] | None = None):
        self.kind, self.label = kind, label
        self._value = value
        self.callback = callback
        self._disabled = False
        self._muted = threading.local()

    @property
    def value(self) -> Any:
        return self._value

    def set(self, value: Any) -> None:
        """Change the value shown, without calling the callback."""
        self._muted.on = True
        try:
            self._write(value)
        finally:
            self._muted.on = False

    def user(self, value: Any = None) -> None:
        """As if a user had entered `value` (a button: clicked): set it, then call the callback."""
        if value is not None:
            self._write(value)
        self._fire()

    @property
    def disabled(self) -> bool:
        return self._disabled

    @disabled.setter
    def disabled(self, flag: bool) -> None:
        self._disabled = bool(flag)

    def _write(self, value: Any) -> None:
        self._value = value

    def _fire(self) -> None:
        if self.callback is not None and not getattr(self._muted, "on", False):
            self.callback(self.value)


class UI:
    """What the app needs of a GUI toolkit. `RecordingUI` implements it in memory, `ViserUI` with viser."""

    # -- GUI panel -----------------------------------------------------------------------------------
    def folder(self, label: str) -> contextlib.AbstractContextManager[None]:
        raise NotImplementedError

    def markdown(self, content: str) -> Control:
        raise NotImplementedError

    def slider(
        self, label: str, lo: float, hi: float, step: float, value: float, on_change: Callable[[float], None]
    ) -> Control:
        raise NotImplementedError

    def button(self, label: str, on_click: Callable[[Any], None]) -> Control:
        raise NotImplementedError

    def checkbox(self, label: str, value: bool, on_change: Callable[[bool], None]) -> Control:
        raise NotImplementedError

    def dropdown(
        self, label: str, options: Sequence[str], value: str, on_change: Callable[[str], None]
    ) -> Control:
        raise NotImplementedError

    def text(self, label: str, value: str, on_change: Callable[[str], None] | None = None) -> Control:
        raise NotImplementedError

    def image(self, label: str, array: np.ndarray) -> Control:
        raise NotImplementedError

    def set_options(self, control: Control, options: Sequence[str], value: str) -> None:
        """Replace a dropdown's options (and its value, without calling back)."""
        raise NotImplementedError

    # -- 3D scene ------------------------------------------------------------------------------------
    def mesh(
        self,
        name: str,
        vertices: np.ndarray,
        faces: np.ndarray,
        color: tuple[int, int, int],
        opacity: float | None = None,
        visible: bool = True,
        position: tuple[float, float, float] = (0.0, 0.0, 0.0),
    ) -> None:
        raise NotImplementedError

    def frustum(
        self,
        name: str,
        c2w_opencv: np.ndarray,
        fov: float,
        aspect: float,
        scale: float,
        color: tuple[int, int, int],
        image: np.ndarray | None = None,
        on_click: Callable[[], None] | None = None,
    ) -> None:
        raise NotImplementedError

    def polyline(
        self, name: str, points: np.ndarray, color: tuple[int, int, int], width: float = 3.0
    ) -> None:
        raise NotImplementedError

    def sphere(self, name: str, position: np.ndarray, radius: float, color: tuple[int, int, int]) -> None:
        raise NotImplementedError

    def set_visible(self, name: str, visible: bool) -> None:
        """Show or hide a scene object and everything under its name."""
        raise NotImplementedError

    def remove(self, prefix: str) -> None:
        """Remove the scene object `prefix` and every object whose name starts with `prefix + "/"`."""
        raise NotImplementedError

    def look_at(self, position: np.ndarray, target: np.ndarray) -> None:
        """The camera new browser tabs start from."""

    def close(self) -> None:
        """Stop serving."""


def _under(name: str, prefix: str) -> bool:
    return name == prefix or name.startswith(prefix.rstrip("/") + "/")


class RecordingUI(UI):
    """The UI in memory: `controls` (label -> Control, later labels suffixed " #2"), `scene` (name ->
    record dict with "kind", "visible" and the arguments) and `log` of (operation, name)."""

    def __init__(self) -> None:
        self.controls: dict[str, Control] = {}
        self.scene: dict[str, dict[str, Any]] = {}
        self.log: list[tuple[str, str]] = []
        self._lock = threading.Lock()
        self._folders: list[str] = []

    def _add(self, kind: str, label: str, value: Any, cb: Callable[[Any], None] | None = None) -> Control:
        key = "/".join([*self._folders, label])
        while key in self.controls:
            key += " #2"
        control = Control(kind, label, value, cb)
        self.controls[key] = control
        return control

    def control(self, label: str) -> Control:
        """The control whose label (or folder/label key) is `label`."""
        if label in self.controls:
            return self.controls[label]
        found = [c for k, c in self.controls.items() if k.split("/")[-1] == label]
        if len(found) != 1:
            raise KeyError(f"{label!r}: {len(found)} controls with this label; have {sorted(self.controls)}")
        return found[0]

    @contextlib.contextmanager
    def folder(self, label: str) -> Iterator[None]:
        self._folders.append(label)
        try:
            yield
        finally:
            self._folders.pop()

    def markdown(self, content: str) -> Control:
        return self._add("markdown", f"markdown{len(self.controls)}", content)

    def slider(self, label, lo, hi, step, value, on_change):  # noqa: D102
        control = self._add("slider", label, float(value), on_change)
        control.range = (float(lo), float(hi), float(step))  # type: ignore[attr-defined]
        return control

    def button(self, label, on_click):  # noqa: D102
        return self._add("button", label, None, on_click)

    def checkbox(self, label, value, on_change):  # noqa: D102
        return self._add("checkbox", label, bool(value), on_change)

    def dropdown(self, label, options, value, on_change):  # noqa: D102
        control = self._add("dropdown", label, value, on_change)
        control.options = list(options)  # type: ignore[attr-defined]
        return control

    def text(self, label, value, on_change=None):  # noqa: D102
        return self._add("text", label, value, on_change)

    def image(self, label, array):  # noqa: D102
        return self._add("image", label, np.asarray(array))

    def set_options(self, control, options, value):  # noqa: D102
        control.options = list(options)  # type: ignore[attr-defined]
        control.set(value)

    def _put(self, name: str, kind: str, **data: Any) -> None:
        with self._lock:
            self.scene[name] = {"kind": kind, "visible": data.pop("visible", True), **data}
            self.log.append((kind, name))

    def mesh(self, name, vertices, faces, color, opacity=None, visible=True, position=(0.0, 0.0, 0.0)):  # noqa: D102
        self._put(
            name, "mesh", vertices=np.asarray(vertices), faces=np.asarray(faces), color=tuple(color),
            opacity=opacity, visible=visible, position=tuple(position),
        )  # fmt: skip

    def frustum(self, name, c2w_opencv, fov, aspect, scale, color, image=None, on_click=None):  # noqa: D102
        self._put(
            name, "frustum", c2w=np.asarray(c2w_opencv), fov=fov, aspect=aspect, scale=scale,
            color=tuple(color), image=image, on_click=on_click,
        )  # fmt: skip

    def polyline(self, name, points, color, width=3.0):  # noqa: D102
        self._put(name, "polyline", points=np.asarray(points), color=tuple(color))

    def sphere(self, name, position, radius, color):  # noqa: D102
        self._put(name, "sphere", position=np.asarray(position), radius=radius, color=tuple(color))

    def set_visible(self, name, visible):  # noqa: D102
        with self._lock:
            for key, rec in self.scene.items():
                if _under(key, name):
                    rec["visible"] = bool(visible)
            self.log.append(("visible" if visible else "hidden", name))

    def visible(self, name: str) -> bool:
        """Whether the object is shown (hidden when it or a parent name was hidden)."""
        return name in self.scene and self.scene[name]["visible"]

    def remove(self, prefix):  # noqa: D102
        with self._lock:
            for key in [k for k in self.scene if _under(k, prefix)]:
                del self.scene[key]
            self.log.append(("remove", prefix))


# -- who may connect --------------------------------------------------------------------------------
LOOPBACK_NAMES = ("localhost", "127.0.0.1", "::1")
ANY_ADDRESS = ("0.0.0.0", "::", "")


def check_host(host: str, timeout: float = 5.0) -> None:
    """Raises ValueError (one line) unless this machine can listen on `host`: it must resolve within
    `timeout` seconds and a socket must bind to one of its addresses (port 0). viser itself retries a
    bad address on 1000 ports and then waits for ever."""
    found: list[Any] = []
    errors: list[str] = []

    def resolve() -> None:
        try:
            found.extend(socket.getaddrinfo(host, 0, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE))
        except (OSError, UnicodeError, ValueError) as exc:
            errors.append(getattr(exc, "strerror", None) or str(exc))

    worker = threading.Thread(target=resolve, name="softnerf-view-host", daemon=True)
    worker.start()
    worker.join(timeout)
    if worker.is_alive():
        raise ValueError(f"--host {host}: not resolved within {timeout:g} s; give an IP address")
    if errors or not found:
        raise ValueError(f"--host {host}: not an address ({errors[0] if errors else 'no address'})")
    for family, kind, proto, _, address in found:
        with socket.socket(family, kind, proto) as s:
            try:
                s.bind(address)
                return
            except OSError as exc:
                errors.append(f"{address[0]}: {exc.strerror or exc}")
    raise ValueError(f"--host {host}: cannot listen there, not an address of this machine ({errors[-1]})")


class RequestGate:
    """Which requests the viser server answers. Every HTTP request (the page, and a WebSocket's opening
    handshake) needs one Host header that names the served address: a loopback name (localhost,
    127.0.0.1, [::1]) or `host`, at the served port; with `host` 0.0.0.0 or ::, also any IP address or
    this machine's name (a DNS name of an attacker's page, "DNS rebinding", is refused). A WebSocket also
    needs an Origin of the same kind (http://localhost:PORT: a page of another site open in the browser
    is refused) and, with a `token`, `?token=TOKEN` in its URL."""

    def __init__(self, host: str, token: str | None = None) -> None:
        self.token = token
        self.any_ip = host in ANY_ADDRESS
        self.names = {*LOOPBACK_NAMES, host.lower().strip("[]")}
        if self.any_ip:
            self.names.add(socket.gethostname().lower())
        self.refused: list[str] = []  # the reasons, one per refused request

    def served(self, netloc: str, port: int) -> bool:
        """Whether `netloc` ("localhost:8080", from a Host header or an Origin) names this server."""
        if not netloc or any(c in netloc for c in "@/?#\\ \t"):
            return False
        try:
            parts = urllib.parse.urlsplit("//" + netloc)
            name, given = parts.hostname, parts.port or 80
        except ValueError:
            return False
        if name is None or given != port:
            return False
        if name in self.names:
            return True
        try:
            return self.any_ip and bool(ipaddress.ip_address(name))
        except ValueError:
            return False

    def refusal(self, path: str, headers: Any, port: int) -> str | None:
        """Why a request (its path with the query, its `websockets` headers) that came in on `port` is
        refused, or None: viser answers it."""
        hosts = headers.get_all("Host")
        if len(hosts) != 1 or not self.served(hosts[0], port):
            return "Host header not this server"
        if not any("websocket" in v.lower() for v in headers.get_all("Upgrade")):
            return None  # a file of the page: viser's own client, no data
        origins = headers.get_all("Origin")
        if len(origins) != 1 or not origins[0].startswith("http://") or not self.served(origins[0][7:], port):
            return "Origin not this server"
        if self.token is not None:
            given = urllib.parse.parse_qs(urllib.parse.urlsplit(path).query).get("token", [""])[0]
            if not hmac.compare_digest(given.encode(), self.token.encode()):
                return "no or wrong token"
        return None


_SERVE_LOCK = threading.Lock()


@contextlib.contextmanager
def gated_serve(gate: RequestGate) -> Iterator[list[bool]]:
    """While viser starts its server: every request goes through `gate` before viser's own handler.

    A documented monkeypatch: viser (1.1) has no hook for the opening handshake. Its
    `WebsockServer._background_worker` (viser/infra/_infra.py) calls
    `websockets.asyncio.server.serve(..., process_request=viser_http_server)`; this replaces that
    function, for as long as `ViserServer()` takes to bind (it returns once the server listens), with one
    that puts `gate` in front of viser's `process_request`, and restores it after. The list yielded
    holds True once viser went through it: `ViserUI` refuses to run without (viser changed)."""
    import websockets.asyncio.server as ws_server

    original, installed = ws_server.serve, []

    def serve(*args: Any, process_request: Any = None, **kwargs: Any) -> Any:
        def process(connection: Any, request: Any) -> Any:
            reason = gate.refusal(request.path, request.headers, int(connection.local_address[1]))
            if reason is not None:
                gate.refused.append(reason)
                print(f"softnerf view: refused a request from {connection.remote_address[0]}: {reason}",
                      file=sys.stderr, flush=True)  # fmt: skip
                return connection.respond(http.HTTPStatus.FORBIDDEN, "Forbidden\n")
            return None if process_request is None else process_request(connection, request)

        installed.append(True)
        return original(*args, process_request=process, **kwargs)

    with _SERVE_LOCK:
        ws_server.serve = serve
        try:
            yield installed
        finally:
            ws_server.serve = original


class _ViserControl(Control):
    """A Control over a viser GUI handle."""

    def __init__(self, kind: str, label: str, handle: Any, callback: Callable[[Any], None] | None = None):
        super().__init__(kind, label, None, callback)
        self.handle = handle
        if callback is not None:
            if kind == "button":
                handle.on_click(lambda _event: self._fire())
            else:
                handle.on_update(lambda _event: self._fire())

    @property
    def value(self) -> Any:
        if self.kind == "markdown":
            return self.handle.content
        if self.kind == "image":
            return self.handle.image
        return None if self.kind == "button" else self.handle.value

    def _write(self, value: Any) -> None:
        if self.kind == "markdown":
            self.handle.content = value
        elif self.kind == "image":
            self.handle.image = value
        elif self.kind != "button":
            self.handle.value = value  # viser calls the update callbacks here, while muted

    @property
    def disabled(self) -> bool:
        return bool(getattr(self.handle, "disabled", False))

    @disabled.setter
    def disabled(self, flag: bool) -> None:
        if hasattr(self.handle, "disabled"):
            self.handle.disabled = bool(flag)


class ViserUI(UI):
    """The UI served by a viser server on `host`:`port` (viser takes the next free port when it is in
    use: `port` is then the one taken). Its banner is not printed; the caller prints the address.
    Requests pass `RequestGate(host, token)` (Host, Origin, and with a `token` the WebSocket's
    `?token=`); `host` is checked first (`check_host`)."""

    def __init__(
        self, host: str = "127.0.0.1", port: int = 8080, label: str = "SoftNeRF", token: str | None = None
    ) -> None:
        viser = import_viser()
        check_host(host)
        self._tf = viser.transforms
        self.token, self.gate = token, RequestGate(host, token)
        with contextlib.redirect_stdout(io.StringIO()), gated_serve(self.gate) as installed:
            self.server = viser.ViserServer(host=host, port=port, label=label, verbose=False)
        if not installed:
            self.server.stop()
            raise RuntimeError(
                "viser did not start its server through websockets.asyncio.server.serve: the viewer's "
                "Host/Origin/token check is not in place, so it does not serve (see gated_serve in "
                "softnerf/viewer/ui.py)"
            )
        self.server.scene.configure_default_lights(enabled=True, cast_shadow=False)  # software WebGL too
        self.host = host
        self.port = int(self.server.get_port())
        self._handles: dict[str, Any] = {}
        self._lock = threading.RLock()
        self._closed = False

    # GUI
    def folder(self, label: str) -> contextlib.AbstractContextManager[None]:
        return self.server.gui.add_folder(label)

    def markdown(self, content: str) -> Control:
        return _ViserControl("markdown", "", self.server.gui.add_markdown(content))

    def slider(self, label, lo, hi, step, value, on_change):  # noqa: D102
        h = self.server.gui.add_slider(
            label, min=float(lo), max=float(hi), step=float(step), initial_value=float(value)
        )
        return _ViserControl("slider", label, h, on_change)

    def button(self, label, on_click):  # noqa: D102
        return _ViserControl("button", label, self.server.gui.add_button(label), on_click)

    def checkbox(self, label, value, on_change):  # noqa: D102
        return _ViserControl("checkbox", label, self.server.gui.add_checkbox(label, bool(value)), on_change)

    def dropdown(self, label, options, value, on_change):  # noqa: D102
        h = self.server.gui.add_dropdown(label, list(options), initial_value=value)
        return _ViserControl("dropdown", label, h, on_change)

    def text(self, label, value, on_change=None):  # noqa: D102
        return _ViserControl("text", label, self.server.gui.add_text(label, value), on_change)

    def image(self, label, array):  # noqa: D102
        return _ViserControl("image", label, self.server.gui.add_image(np.asarray(array), label=label))

    def set_options(self, control, options, value):  # noqa: D102
        control._muted.on = True
        try:
            control.handle.options = list(options)
            control.handle.value = value
        finally:
            control._muted.on = False

    # scene
    def _keep(self, name: str, handle: Any) -> None:
        with self._lock:
            self._handles[name] = handle

    def mesh(self, name, vertices, faces, color, opacity=None, visible=True, position=(0.0, 0.0, 0.0)):  # noqa: D102
        h = self.server.scene.add_mesh_simple(
            name, np.asarray(vertices, np.float32), np.asarray(faces, np.uint32), color=tuple(color),
            opacity=opacity, visible=visible, position=tuple(position), side="double", cast_shadow=False,
            receive_shadow=False,
        )  # fmt: skip
        self._keep(name, h)

    def frustum(self, name, c2w_opencv, fov, aspect, scale, color, image=None, on_click=None):  # noqa: D102
        c2w = np.asarray(c2w_opencv, dtype=np.float64)
        h = self.server.scene.add_camera_frustum(
            name, fov=float(fov), aspect=float(aspect), scale=float(scale), color=tuple(color), image=image,
            wxyz=self._tf.SO3.from_matrix(c2w[:3, :3]).wxyz, position=c2w[:3, 3], thickness=1.5,
            thickness_units="screen", cast_shadow=False, receive_shadow=False,
        )  # fmt: skip
        if on_click is not None:
            h.on_click(lambda _event: on_click())
        self._keep(name, h)

    def polyline(self, name, points, color, width=3.0):  # noqa: D102
        p = np.asarray(points, dtype=np.float32)
        segments = np.stack([p[:-1], p[1:]], axis=1)
        self._keep(
            name,
            self.server.scene.add_line_segments(
                name, segments, colors=tuple(color), thickness=width, thickness_units="screen"
            ),
        )

    def sphere(self, name, position, radius, color):  # noqa: D102
        h = self.server.scene.add_icosphere(
            name,
            radius=float(radius),
            color=tuple(color),
            position=tuple(np.asarray(position, float)),
            cast_shadow=False,
            receive_shadow=False,
        )
        self._keep(name, h)

    def set_visible(self, name, visible):  # noqa: D102
        with self._lock:
            for key, h in self._handles.items():
                if _under(key, name):
                    h.visible = bool(visible)

    def remove(self, prefix):  # noqa: D102
        with self._lock:
            for key in [k for k in self._handles if _under(k, prefix)]:
                self._handles.pop(key).remove()

    def look_at(self, position, target):  # noqa: D102
        self.server.initial_camera.position = tuple(np.asarray(position, float))
        self.server.initial_camera.look_at = tuple(np.asarray(target, float))

    def close(self) -> None:  # noqa: D102
        if not self._closed:
            self._closed = True
            self.server.stop()

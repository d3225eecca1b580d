"""The explorer's live 3D view (ipywidgets): one card's maps as a surface displaced by its
integrated normals (`matview.app.preview3d.surface_heights`, `matview.render.gl.surface`), lit by
the shared light, on its own frame thread with its own GL context; a drag turns the camera, the
wheel moves it nearer or further."""

from __future__ import annotations

from typing import Callable

import ipywidgets as widgets
import numpy as np
from ipyevents import Event

from matview.app import imaging
from matview.app.cards import styled
from matview.app.frames import FrameLoop

PREVIEW_SIZE = (320, 240)
PREVIEW_CAMERA = (-90.0, 40.0, 3.4)  # azimuth, elevation (degrees), distance: oblique from -y


class Preview3DView:
    """The 3D view of `state`'s card `seed` (`start`), hidden until it has drawn; `frames_sent`
    counts its frames; `on_error(exception)` gets what drawing raises."""

    def __init__(self, state, *, fps: float, on_error: Callable[[BaseException], None]):
        self.state = state
        self.image = styled(widgets.Image(format="png", layout=widgets.Layout(width="320px", display="none")),
                            "matview-preview3d")
        self.status = styled(widgets.HTML(), "matview-preview3d-status")
        self.button = styled(widgets.Button(description="3D view", icon="cube", disabled=True,
                                            tooltip="the card with the blue outline (or the picked one) as a "
                                                    "displaced 3D surface under the shared light"),
                             "matview-preview3d-button")
        self.tiles = styled(widgets.Checkbox(description="tile 3×3", tooltip="repeat the material 3×3"),
                            "matview-preview3d-tiles")
        self.box = widgets.VBox([widgets.HBox([self.button, self.tiles, self.status]), self.image])
        self._shown = {"seed": None, "renderer": None, "material": None, "camera": list(PREVIEW_CAMERA), "last": None}
        self.frames_sent = 0
        self._frames = FrameLoop(self._draw, fps=fps, on_error=on_error, cleanup=self._release,
                                 name="matview-frames-3d")
        self.button.on_click(lambda _: self.start(self.state.focus))
        self.tiles.observe(lambda change: self._frames.request(), names="value")
        self._events = Event(source=self.image, watched_events=["mousemove", "mousedown", "wheel"],
                             prevent_default_action=True, throttle_or_debounce="throttle", wait=30)
        self._events.on_dom_event(self._pointer)

    @property
    def seed(self) -> int | None:
        """The card shown (None: none)."""
        return self._shown["seed"]

    @property
    def camera(self) -> list[float]:
        """[azimuth, elevation (degrees), distance] of the camera."""
        return self._shown["camera"]

    def request(self) -> None:
        """Draw again (the light or the card changed) when a card is shown."""
        if self._shown["seed"] is not None:
            self._frames.request()

    def start(self, seed: int | None = None) -> None:
        """Show card `seed` (default: the picked or first card) live in 3D: it follows the shared
        light; dragging on it turns the camera, the wheel moves it nearer or further."""
        cards = {card.seed: card for card in self.state.cards if card.maps is not None}
        seed = seed if seed in cards else self.state.selection if self.state.selection in cards else next(iter(cards), None)
        if seed is None:
            return
        self._shown["seed"] = seed
        self.status.value = (f"seed {seed}, displaced by its integrated normals, under the current light · "
                             "drag to turn, wheel to zoom")
        self._frames.request()

    def clear(self) -> None:
        """Hide the 3D preview of a capture that is no longer on screen."""
        self._shown["seed"] = None
        self.button.disabled = not self.state.cards
        self.image.layout.display = "none"
        self.image.value = b""
        self.status.value = ""

    def _draw(self) -> bool:
        """One frame of the 3D view on its own thread (its own GL context)."""
        preview = self._shown
        seed = preview["seed"]
        if seed is None:
            return False
        try:
            card = self.state.card(seed)
        except ValueError:
            return False
        if card.maps is None:
            return False
        from matview.app.preview3d import surface_heights
        from matview.render.gl.surface import SurfaceRenderer, orbit_camera

        if preview["renderer"] is None:
            preview["renderer"] = SurfaceRenderer(PREVIEW_SIZE)
        material = (seed, card.version)  # read before the maps (see `Explorer._relight`)
        if preview["material"] != material:
            maps = card.maps
            preview["renderer"].set_material(maps, surface_heights(maps))
            preview["material"] = material
        tiles = 3 if self.tiles.value else 1
        eye = orbit_camera(*preview["camera"])
        key = (preview["material"], tuple(np.round(self.state.light, 5)), tuple(preview["camera"]), tiles)
        if key == preview["last"]:
            return False
        image = preview["renderer"].render(self.state.light, eye, tiles=tiles)
        if self._shown["seed"] != seed:
            return False  # cleared meanwhile
        with self.image.hold_sync():
            self.image.value = imaging.encode(image, "png")[0]
        self.image.layout.display = ""
        self.button.disabled = False
        preview["last"] = key
        self.frames_sent += 1
        return False

    def _pointer(self, event: dict) -> None:
        camera = self._shown["camera"]
        if event.get("type") == "wheel":
            camera[2] = float(np.clip(camera[2] * (1.1 if event.get("deltaY", 0) > 0 else 1 / 1.1), 1.5, 12.0))
        elif event.get("type") == "mousedown":
            self._shown["drag"] = (event.get("relativeX", 0), event.get("relativeY", 0))
            return
        elif event.get("buttons", 0) & 1 and self._shown.get("drag") is not None:
            x0, y0 = self._shown["drag"]
            x, y = event.get("relativeX", 0), event.get("relativeY", 0)
            self._shown["drag"] = (x, y)
            camera[0] = (camera[0] - 0.5 * (x - x0)) % 360.0
            camera[1] = float(np.clip(camera[1] + 0.5 * (y - y0), 5.0, 89.0))
        else:
            return
        self._frames.request()

    def _release(self) -> None:
        renderer = self._shown.get("renderer")
        self._shown.update(renderer=None, material=None, last=None)
        if renderer is not None:
            renderer.close()

    def close(self) -> None:
        self._frames.close()
        self._events.close()

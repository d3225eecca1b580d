"""The explorer's compare view: one replicate large beside the input photo, both under the
capture lighting (the re-render the ranking compares with the photo), with an A/B wipe, a
difference heat map, the four maps with their legends and a pixel readout.

`compare_images` and `pixel_readout` are plain numpy; `CompareView` (ipywidgets) binds them to
an `ExplorerState`'s `compare_seed`, `compare_mode` and `wipe`. The wipe mode is drawn by the
page (`matview.app.wipe.WipeView`: the two images stacked, the line a clip), so dragging it
costs no kernel round trip; `wipe` composes the same picture in numpy.
"""

from __future__ import annotations

import html
import threading
from typing import Any

import numpy as np

from matview.app import imaging
from matview.app.wipe import WipeView
from matview.capture.uncertainty import heat_map

COMPARE_MODES = ("side by side", "wipe", "difference")
DIFFERENCE_SCALE = 0.25  # |photo - render| in display units shown brightest
MAP_LEGENDS = {
    "diffuse": "diffuse albedo (sRGB-ish, gamma 2.2)",
    "specular": "specular albedo F0 (gamma 2.2)",
    "roughness": "roughness: black 0 (mirror) … white 1 (matte)",
    "normals": "normals: RGB = n·0.5 + 0.5 (flat = lavender)",
}


def wipe(a: np.ndarray, b: np.ndarray, position: float) -> np.ndarray:
    """(H, W, 3) uint8: `a` left of column round(position·W), `b` right of it, a white line between."""
    if a.shape != b.shape:
        raise ValueError(f"wipe needs images of one shape, got {a.shape} and {b.shape}")
    column = int(round(float(np.clip(position, 0.0, 1.0)) * a.shape[1]))
    image = np.array(b, copy=True)
    image[:, :column] = a[:, :column]
    image[:, min(column, a.shape[1] - 1)] = 255
    return image


def difference(photo: np.ndarray, render: np.ndarray, scale: float = DIFFERENCE_SCALE) -> np.ndarray:
    """(H, W, 3) uint8 heat map of the mean |photo - render| over RGB of two uint8 display images;
    `scale` (in [0, 1] display units) shows brightest."""
    delta = np.abs(photo.astype(np.float32) - render.astype(np.float32)).mean(axis=-1) / 255.0
    return heat_map(delta, scale)[0]


def compare_images(photo: np.ndarray, render: np.ndarray, mode: str, position: float = 0.5) -> np.ndarray:
    """The large view's image of `mode` (COMPARE_MODES): the render (side by side: the photo
    goes in its own image), the photo|render wipe at `position`, or the difference heat map."""
    if mode == "side by side":
        return render
    if mode == "wipe":
        return wipe(photo, render, position)
    if mode == "difference":
        return difference(photo, render)
    raise ValueError(f"unknown compare mode {mode!r}; expected one of {', '.join(COMPARE_MODES)}")


def pixel_readout(maps: np.ndarray, photo: np.ndarray, render: np.ndarray, u: float, v: float) -> dict[str, Any]:
    """The values under the pointer at (u, v) in [0, 1]² (top-left origin) of (10, H, W) maps and
    the (H, W, 3) uint8 photo and render shown beside them."""
    height, width = maps.shape[-2:]
    row = int(np.clip(v * height, 0, height - 1))
    column = int(np.clip(u * width, 0, width - 1))
    pixel = maps[:, row, column]
    return {"row": row, "column": column, "diffuse": pixel[0:3].round(4).tolist(), "specular": pixel[3:6].round(4).tolist(),
            "roughness": round(float(pixel[6]), 4), "normal": pixel[7:10].round(4).tolist(),
            "photo": photo[row, column].tolist(), "render": render[row, column].tolist()}


def readout_html(readout: dict[str, Any]) -> str:
    def triple(values):
        return "(" + ", ".join(f"{v:.3f}" if isinstance(v, float) else str(v) for v in values) + ")"

    return (f"<code>pixel ({readout['column']}, {readout['row']}) · diffuse {triple(readout['diffuse'])} · "
            f"specular {triple(readout['specular'])} · roughness {readout['roughness']:.3f} · "
            f"normal {triple(readout['normal'])} · photo {triple(readout['photo'])} · "
            f"render {triple(readout['render'])}</code>")


class CompareView:
    """The large view of `state.compare_seed` (hidden while it is None)."""

    def __init__(self, state):
        import ipywidgets as widgets
        from ipyevents import Event

        from matview.app.cards import styled

        self.state = state
        self._lock = threading.RLock()
        self._cache: dict = {}
        self.frames_sent = 0
        self.title = styled(widgets.HTML(), "matview-compare-title")
        self.mode = styled(widgets.ToggleButtons(options=list(COMPARE_MODES), description="compare",
                                                 tooltips=["the photo and the re-render side by side",
                                                           "drag on the image to wipe between photo (left) and re-render",
                                                           "where the re-render differs from the photo"]),
                           "matview-compare-mode")
        self.wipe_slider = styled(widgets.FloatSlider(min=0.0, max=1.0, step=0.01, description="wipe",
                                                      continuous_update=True, tooltip="photo left of the line"),
                                  "matview-compare-wipe")
        self.zoom = styled(widgets.IntSlider(value=2, min=1, max=8, description="zoom ×",
                                             tooltip="pixels on screen per map pixel"), "matview-compare-zoom")
        self.close_button = styled(widgets.Button(description="Close", icon="times", tooltip="close the large view (Esc)"),
                                   "matview-compare-close")
        self.photo_image = styled(widgets.Image(format="png"), "matview-compare-photo")
        self.main_image = styled(widgets.Image(format="png"), "matview-compare-image")
        self.wipe_view = styled(WipeView(self._wipe_pointer), "matview-compare-wipe-view")
        self.wipe_view.layout.display = "none"
        self.photo_caption = widgets.HTML("<b>input photo</b> (the capture light)")
        self.main_caption = styled(widgets.HTML(), "matview-compare-caption")
        self.readout = styled(widgets.HTML("<i>move the pointer over an image for the values under it</i>"),
                              "matview-compare-readout")
        self.map_images = {name: styled(widgets.Image(format="png"), f"matview-compare-{name}") for name in MAP_LEGENDS}
        self.maps_box = widgets.HBox([widgets.VBox([image, widgets.HTML(f"<small>{html.escape(MAP_LEGENDS[name])}</small>")],
                                                   layout=widgets.Layout(width="160px"))
                                      for name, image in self.map_images.items()])
        self.photo_panel = widgets.VBox([self.photo_caption, self.photo_image])
        self.box = styled(widgets.VBox([
            widgets.HBox([self.title, self.close_button]),
            widgets.HBox([self.mode, self.wipe_slider, self.zoom]),
            widgets.HBox([self.photo_panel, widgets.VBox([self.main_caption, self.main_image, self.wipe_view])]),
            self.readout, self.maps_box,
        ], layout=widgets.Layout(display="none")), "matview-compare")
        self._links = [widgets.link((state, "compare_mode"), (self.mode, "value")),
                       widgets.link((state, "wipe"), (self.wipe_slider, "value")),
                       widgets.link((state, "wipe"), (self.wipe_view, "position"))]
        self.close_button.on_click(lambda _: setattr(state, "compare_seed", None))
        self.events = [Event(source=image, watched_events=["mousemove", "mousedown"], prevent_default_action=True,
                             throttle_or_debounce="throttle", wait=30) for image in (self.photo_image, self.main_image)]
        for event in self.events:
            event.on_dom_event(self._pointer)
        state.observe(self.update, names=["compare_seed", "compare_mode", "wipe", "camera_distance", "variant"])
        self.zoom.observe(lambda change: self._zoomed(), names="value")

    def _images(self):
        """(maps, photo, render) of the compared card, cached by its maps' version."""
        import torch

        from matview.capture.ranking import capture_lighting_renders

        state = self.state
        card = state.card(state.compare_seed)
        key = (card.seed, card.version, tuple(state.photos), state.variant, state.camera_distance,
               tuple(state.corners), state.white_balance)
        if self._cache.get("key") != key:
            maps = np.asarray(card.maps, dtype=np.float32)
            if self._cache.get("size") != maps.shape[-1]:  # a new size: about 512 px on screen to start with
                self.zoom.value = int(np.clip(round(512 / maps.shape[-1]), 1, self.zoom.max))
            photos = state.framed_photos(maps.shape[-1])
            renders, photo = capture_lighting_renders(torch.from_numpy(maps[None]), photos, state.parsed_variant,
                                                      camera_distance=state.camera_distance,
                                                      flash=_flash_geometry(state, photos))
            photo_shown = imaging.to_display(photo.permute(1, 2, 0).numpy())
            render_shown = imaging.to_display(renders[0].permute(1, 2, 0).numpy())
            self._cache = {"key": key, "maps": maps, "size": maps.shape[-1], "photo": photo_shown, "render": render_shown,
                           "photo_png": imaging.encode(photo_shown, "png")[0],
                           "render_png": imaging.encode(render_shown, "png")[0]}
            for name, image in self.map_images.items():
                image.value = imaging.encode(imaging.map_image(maps, name), "png")[0]
                image.layout.width = "150px"
        return self._cache["maps"], self._cache["photo"], self._cache["render"]

    def update(self, change=None) -> None:
        """Show the compared card in the current mode (or hide the view)."""
        state = self.state
        with self._lock:
            if state.compare_seed is None or state.compare_seed not in [c.seed for c in state.cards]:
                self.box.layout.display = "none"
                return
            card = state.card(state.compare_seed)
            if card.maps is None:
                return
            wiping = state.compare_mode == "wipe"
            try:
                maps, photo, render = self._images()
                image = None if wiping else compare_images(photo, render, state.compare_mode, state.wipe)
            except Exception as error:
                state.log_message(f"the compare view failed: {type(error).__name__}: {error}")
                return
            self.photo_panel.layout.display = "" if state.compare_mode == "side by side" else "none"
            self.wipe_slider.layout.display = self.wipe_view.layout.display = "" if wiping else "none"
            self.main_image.layout.display = "none" if wiping else ""
            rank = f", rank {card.rank}" if card.rank is not None else ""
            self.title.value = f"<b>seed {card.seed}{rank}</b> at {maps.shape[-1]}² (the maps' full size)"
            self.main_caption.value = {
                "side by side": "<b>re-render</b> under the capture light",
                "wipe": "<b>photo</b> left of the line, <b>re-render</b> right",
                "difference": f"<b>|photo − re-render|</b>: black 0 … pale yellow ≥ {DIFFERENCE_SCALE:g}"}[state.compare_mode]
            if wiping:
                with self.wipe_view.hold_sync():
                    self.wipe_view.photo, self.wipe_view.render = self._cache["photo_png"], self._cache["render_png"]
            else:
                with self.main_image.hold_sync():
                    self.main_image.value = imaging.encode(image, "png")[0]
            if state.compare_mode == "side by side":
                self.photo_image.value = self._cache["photo_png"]
            self._zoomed()
            self.box.layout.display = ""
            self.frames_sent += 1

    def _zoomed(self) -> None:
        maps = self._cache.get("maps")
        if maps is not None:
            width = f"{maps.shape[-1] * self.zoom.value}px"
            self.main_image.layout.width = self.photo_image.layout.width = width
            self.wipe_view.display_width = maps.shape[-1] * self.zoom.value

    def _pointer(self, event: dict) -> None:
        width, height = event.get("boundingRectWidth") or 1, event.get("boundingRectHeight") or 1
        u = float(np.clip(event.get("relativeX", 0) / width, 0.0, 1.0))
        v = float(np.clip(event.get("relativeY", 0) / height, 0.0, 1.0))
        if self.state.compare_mode == "wipe" and (event.get("type") == "mousedown" or event.get("buttons", 0) & 1):
            self.state.wipe = u
        self._show_readout(u, v)

    def _wipe_pointer(self, u: float, v: float, dragging: bool) -> None:
        """The page's wipe view: the pointer at (u, v); a drag has moved the line to u."""
        if dragging:
            self.state.wipe = u
        self._show_readout(u, v)

    def _show_readout(self, u: float, v: float) -> None:
        cache = self._cache
        if "maps" in cache:
            self.readout.value = readout_html(pixel_readout(cache["maps"], cache["photo"], cache["render"], u, v))

    def close(self) -> None:
        self.state.unobserve(self.update, names=["compare_seed", "compare_mode", "wipe", "camera_distance", "variant"])
        for link in self._links:
            link.unlink()
        for event in self.events:
            event.close()
        self.wipe_view.close()


def _flash_geometry(state, photos):
    """The flash geometry the capture assumed for these photos (`matview.capture.flash_geometry`,
    the capture default's mode at the explorer's camera distance), None where there is no flash."""
    from matview.capture.flash_geometry import resolve
    from matview.core.settings import CAPTURE

    variant = state.parsed_variant
    if not (variant.has_flash and variant.photos_needed == 1) or not photos:
        return None
    mode = CAPTURE.flash_geometry if CAPTURE.flash_geometry != "estimate-fov" else "estimate"
    return resolve(mode, photos[0], float(state.camera_distance))

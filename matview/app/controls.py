"""The explorer's settings panel (ipywidgets): the photo path(s) and upload, the corners and
white balance of the framing (the photo shown for four clicks), and the capture settings of
`matview.app.settings.ExplorerSettings`, each widget linked to its trait of an `ExplorerState`."""

from __future__ import annotations

import html
from pathlib import Path

import ipywidgets as widgets
import numpy as np
from ipyevents import Event

from matview.app import imaging
from matview.app.cards import styled
from matview.app.inputs import MAX_UPLOAD_BYTES
from matview.app.panels import guarded
from matview.app.settings import VARIANTS
from matview.app.upload import ChunkedUpload
from matview.core.settings import RANKINGS

FRAME_PIXELS = 480  # the longer side of the photo shown for clicking the corners
#: the traits linked one to one to a widget of the same name
LINKED = ("variant", "camera_distance", "num_seeds", "first_seed", "steps", "photo_guidance", "tileable", "ranking",
          "export_format")


class SettingsPanel:
    """The settings of `state` as widgets (`box`); the photo fields and the state's photos follow
    each other, the corners are clicked on the photo (`frame_box`), errors show in `message`."""

    def __init__(self, state):
        self.state = s = state
        narrow = widgets.Layout(width="190px")
        wide = widgets.Layout(width="auto", flex="1 1 auto", min_width="200px", max_width="720px")
        self.photo_path = styled(widgets.Text(value=s.photos[0] if s.photos else "", description="photo",
                                               placeholder="path to a photo", layout=wide, continuous_update=False,
                                               tooltip=s.photos[0] if s.photos else "path to a photo"),
                                  "matview-photo")
        self.photo_path2 = styled(widgets.Text(value=s.photos[1] if len(s.photos) > 1 else "", description="no-flash",
                                                placeholder="second photo (flash/no-flash)", layout=wide,
                                                continuous_update=False,
                                                tooltip="the no-flash photo of a flash/no-flash pair"), "matview-photo2")
        self.upload = styled(ChunkedUpload(self._uploaded, self._upload_error, max_bytes=MAX_UPLOAD_BYTES,
                                           tooltip=f"upload one photo (two for flash/no-flash), up to "
                                                   f"{MAX_UPLOAD_BYTES / 2**20:.0f} MiB each"), "matview-upload")
        self.variant = styled(widgets.Dropdown(options=list(VARIANTS), description="variant", layout=narrow,
                                               tooltip="how the photo was lit"), "matview-variant")
        self.camera_distance = styled(widgets.BoundedFloatText(min=1.01, max=100.0, step=0.1, description="camera distance",
                                                                layout=widgets.Layout(width="220px"),
                                                                style={"description_width": "110px"},
                                                                tooltip="camera distance (the material spans [-1, 1])"),
                                      "matview-camera-distance")
        self.fov = styled(widgets.BoundedFloatText(min=1.0, max=89.9, step=1.0, description="fov °", layout=narrow,
                                                   tooltip="the camera's field of view"), "matview-fov")
        self.num_seeds = styled(widgets.BoundedIntText(min=1, max=64, description="seeds", layout=narrow,
                                                       tooltip="replicates to sample, one per seed"), "matview-num-seeds")
        self.first_seed = styled(widgets.IntText(description="first seed", layout=narrow, tooltip="seed of the first replicate"),
                                 "matview-first-seed")
        self.steps = styled(widgets.BoundedIntText(min=1, max=1000, description="steps", layout=narrow,
                                                   tooltip="sampler steps"), "matview-steps")
        self.photo_guidance = styled(widgets.BoundedFloatText(
            min=0.0, max=100.0, step=0.5, description="photo fit", layout=narrow,
            tooltip="photo-consistency guidance: 0 samples as the paper does; 1 pulls every step's "
                    "estimate towards re-rendering the photo (sharper, truer colours, ~3x the time)"),
            "matview-photo-guidance")
        self.photo_guidance_cost = styled(widgets.HTML(), "matview-photo-guidance-cost")
        self.ranking = styled(widgets.Dropdown(options=[(name.replace("_", " "), name) for name in RANKINGS],
                                               description="rank by", layout=widgets.Layout(width="230px"),
                                               tooltip="how the cards are ranked: render error (the paper's), consensus "
                                                       "(the medoid first), learned (a ranker file from matview session "
                                                       "fit-ranker, set as ranker_file=). Hover a card's rank for its features."),
                              "matview-ranking")
        self.ranker_file = styled(widgets.Text(placeholder="ranker.json (for learned)", layout=widgets.Layout(width="230px"),
                                               tooltip="the learned ranker: a file written by matview session fit-ranker"),
                                  "matview-ranker-file")
        self.tileable = styled(widgets.Checkbox(description="tileable", indent=False, layout=widgets.Layout(width="90px"),
                                                tooltip="maps that tile without a seam (see them with 3D preview, tile 3×3)"),
                               "matview-tileable")
        self.model = styled(widgets.Combobox(description="model", placeholder="default", layout=wide,
                                             options=_model_choices(), ensure_option=False,
                                             tooltip="a model name (the embedded ones and those `matview import-weights` "
                                                     "installed are offered) or checkpoint folder; empty: the default model"),
                            "matview-model")
        self.resolution = styled(widgets.BoundedIntText(min=0, max=4096, step=32, description="size px",
                                                         tooltip="replicate size; 0: the default (twice the model's own with photo fit: sampled at its own size and refined)", layout=narrow),
                                  "matview-resolution")
        self.export_format = styled(widgets.Dropdown(options=[("glTF 2.0", "gltf"), ("MaterialX", "materialx"), ("Poly Haven", "polyhaven"),
                                                               ("ambientCG", "ambientcg"), ("Unreal", "unreal"),
                                                               ("Unity", "unity"), ("Blender", "blender")],
                                                      description="export", layout=narrow,
                                                      tooltip="what a pick exports besides the map images"),
                                    "matview-export-format")
        self.message = styled(widgets.HTML(), "matview-message")
        self.corners_toggle = styled(widgets.ToggleButton(
            description="Corners", icon="crop", layout=widgets.Layout(width="110px"),
            tooltip="rectify the photo: show it and click the four corners of a square patch of the material"),
            "matview-corners-toggle")
        self.corners_clear = styled(widgets.Button(description="No corners", icon="times",
                                                   layout=widgets.Layout(width="120px"),
                                                   tooltip="forget the corners: the photo is centre-cropped again"),
                                    "matview-corners-clear")
        self.white_balance = styled(widgets.Text(description="white bal.", placeholder="auto or X,Y,W,H of a grey patch",
                                                 continuous_update=False, layout=widgets.Layout(width="330px"),
                                                 tooltip="white balance: auto (grey world) or the X,Y,W,H pixels of a "
                                                         "grey or white patch in the photo; empty: none"),
                                    "matview-white-balance")
        self.corners_status = styled(widgets.HTML(), "matview-corners-status")
        self.frame_image = styled(widgets.Image(format="png", layout=widgets.Layout(width=f"{FRAME_PIXELS}px",
                                                                                  max_width="100%")),
                                  "matview-frame-photo")
        self.frame_box = styled(widgets.VBox([
            widgets.HTML("<b>click the four corners of a square patch of the material</b> (any order; a fifth click "
                         "starts again): the photo is warped to that square before capture"),
            self.frame_image], layout=widgets.Layout(display="none")), "matview-frame")
        self.box = styled(widgets.VBox([
            widgets.HBox([self.photo_path, self.upload]), self.photo_path2,
            widgets.HBox([self.corners_toggle, self.corners_clear, self.white_balance, self.corners_status]),
            self.frame_box,
            widgets.HBox([self.variant, self.camera_distance, self.fov]),
            widgets.HBox([self.num_seeds, self.first_seed, self.steps, self.photo_guidance, self.photo_guidance_cost]),
            widgets.HBox([self.model, self.resolution, self.export_format]),
            widgets.HBox([self.ranking, self.ranker_file, self.tileable]),
            self.message,
        ]), "matview-controls")
        self._links = [widgets.link((s, "fov"), (self.fov, "value"), transform=(lambda v: round(v, 2), lambda v: v))]
        self._links += [widgets.link((s, trait), (getattr(self, trait), "value")) for trait in LINKED]
        self._links.append(widgets.link((s, "resolution"), (self.resolution, "value"),
                                        transform=(lambda size: size or 0, lambda size: size or None)))
        self.model.value = "" if s.model is None else s.model_id
        self.model.disabled = s.model is not None and not isinstance(s.model, (str, Path))
        self.model.observe(self._model_edited, names="value")
        self.ranker_file.value = s.ranker_file or ""
        self.ranker_file.observe(lambda change: setattr(self.state, "ranker_file", change.new.strip() or None), names="value")
        self.photo_path.observe(self._photo_edited, names="value")
        self.white_balance.value = s.white_balance
        self._links.append(widgets.link((s, "white_balance"), (self.white_balance, "value")))
        self.corners_toggle.observe(lambda change: self._frame_toggled(), names="value")
        self.corners_clear.on_click(lambda _: self.state.clear_corners())
        self._frame_events = Event(source=self.frame_image, watched_events=["click"], prevent_default_action=True)
        self._frame_events.on_dom_event(self._frame_clicked)
        self._frame = {"key": None, "image": None, "scale": 1.0}
        s.observe(lambda change: guarded(self.state, "drawing the corners", self._draw_frame),
                  names=["corner_clicks", "photos"])
        self._corners_changed()
        s.observe(self._corners_changed, names=["corner_clicks", "corners"])
        self.photo_path2.observe(self._photo_edited, names="value")
        s.observe(self._photos_changed, names="photos")
        s.observe(self._cost_changed, names=["photo_guidance", "photo_guidance_iterations"])
        s.observe(self.show_error, names=["running", "status", "error"])

    def refresh(self) -> None:
        """Show the state as it is now (the view calls it once it is built)."""
        self.show_error()
        self._cost_changed()

    def show_error(self, change=None) -> None:
        s = self.state
        self.message.value = f"⚠ {html.escape(s.error)}" if s.error else ""
        self.photo_path.tooltip = s.photos[0] if s.photos else "path to a photo"

    def _cost_changed(self, change=None) -> None:
        self.photo_guidance_cost.value = f"<i>{html.escape(self.state.photo_guidance_cost)}</i>"

    def _frame_toggled(self) -> None:
        self.frame_box.layout.display = "" if self.corners_toggle.value else "none"
        if self.corners_toggle.value:
            guarded(self.state, "showing the photo for its corners", self._draw_frame)

    def _draw_frame(self) -> None:
        """The whole photo (FRAME_PIXELS on its longer side) with the corners clicked so far."""
        if not self.corners_toggle.value or not self.state.photos:
            return
        path = self.state.photos[0]
        if self._frame["key"] != path:
            from matview.core.io import image_size, read_photo_region

            width, height = image_size(path)
            photo = read_photo_region(path, (0, 0, width, height), max_side=FRAME_PIXELS)
            self._frame.update(key=path, image=imaging.to_display(np.moveaxis(photo.numpy(), 0, -1)),
                               scale=width / photo.shape[-1])
        scale = self._frame["scale"]
        clicks = [(x / scale, y / scale) for x, y in self.state.corner_clicks]
        image = imaging.draw_corners(self._frame["image"], clicks, closed=len(clicks) == 4)
        self.frame_image.value = imaging.encode(image, "png")[0]

    def _frame_clicked(self, event: dict) -> None:
        """A click on the shown photo: a corner at that point of the photo's own pixels."""
        if "dataX" not in event or self._frame["key"] is None:
            return
        scale = self._frame["scale"]
        guarded(self.state, "adding a corner", self.state.add_corner, event["dataX"] * scale, event["dataY"] * scale)

    def _corners_changed(self, change=None) -> None:
        s = self.state
        if len(s.corners) == 8:
            points = " ".join(f"({s.corners[i]:.0f}, {s.corners[i + 1]:.0f})" for i in range(0, 8, 2))
            self.corners_status.value = f"<span class='matview-corners-set'>rectified to the square of {points}</span>"
        elif s.corner_clicks:
            self.corners_status.value = f"{len(s.corner_clicks)} of 4 corners"
        else:
            self.corners_status.value = "<i>no corners: the centre square of the photo</i>"
        self.corners_clear.disabled = not (s.corners or s.corner_clicks)

    def _model_edited(self, change) -> None:
        self.state.model = change.new.strip() or None

    def _photo_edited(self, change=None) -> None:
        photos = [p.strip() for p in (self.photo_path.value, self.photo_path2.value) if p.strip()]
        if photos != list(self.state.photos):
            self.state.photos = photos

    def _photos_changed(self, change) -> None:
        photos = list(change.new)
        self.photo_path.value = photos[0] if photos else ""
        self.photo_path2.value = photos[1] if len(photos) > 1 else ""

    def _uploaded(self, files: list[tuple[str, bytes]]) -> None:
        """The chosen photos have arrived (`ChunkedUpload`); an error shows beside the button and in the log."""
        self.state.use_uploads(files)

    def _upload_error(self, message: str) -> None:
        self.state.log_message(message)

    def close(self) -> None:
        self._frame_events.close()
        for link in self._links:
            link.unlink()


def _model_choices() -> list[str]:
    """The names the model field offers: the embedded models, then the installed ones; [] if
    the models folder cannot be read (the field still takes any name or path)."""
    from matview.diffusion.models import model_names

    try:
        return model_names()
    except OSError:
        return []

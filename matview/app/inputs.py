"""The explorer's input, with no widgets: `PhotoInput`, a part of `matview.app.state.ExplorerState`,
holds the photo path(s), checks them as `matview capture` would, keeps uploaded photos, and
frames them (the corners clicked on the photo, the white balance) as capture frames them."""

from __future__ import annotations

import hashlib
import re
from pathlib import Path

from traitlets import HasTraits, List, Unicode

from matview.app.settings import explorer_wording
from matview.core import demo, variants

UPLOAD_FOLDER = "matview-uploads"
MAX_UPLOAD_BYTES = 256 << 20  # an uploaded photo's largest size


def default_photo() -> Path:
    """The demo photograph shipped with matview: the colocated variant's bundled flash photo
    (`matview.core.demo.photos`)."""
    return demo.photos(variants.COLOCATED)[0]


class PhotoInput(HasTraits):
    """The current input and its framing. A part of `ExplorerState`: a new input clears what was
    sampled from the old one (the state's cards, run and pick); errors go to `error`, `status`
    and the log."""

    photos = List(Unicode(), help="input photo path(s); flash/no-flash takes two")

    def _input_changed(self, change) -> None:
        """A new photo, variant or framing: what was sampled from the old one no longer belongs on
        screen. A new photo also clears the corners (they were the old photo's)."""
        if change.name == "photos":
            self.corner_clicks = []
            if self.corners:
                self.corners = []  # observed: comes back here for the rest
                return
        self.cancel(followed=False)  # a run of another page that this one follows goes on
        with self._lock:
            self._stop_following()
            self._run_id += 1
            self._run_folder = None
            self.running = False
            self.result = None
            self.selection = None
            self.last_pick = {}
            self.cards = []
            self.compare_seed = self.focus = None
            self._active_pick = None  # the pick of the old input stands; the next one is for the new input
        self._check_input()

    def _check_input(self) -> bool:
        """Check the photos as `matview capture` would; on failure `error` and `status` say why."""
        try:
            if not self.photos:
                raise ValueError("no input photo: type a photo path or upload one")
            from matview.capture import check_photos

            check_photos(list(self.photos), self.parsed_variant, framing=self.framing())
        except Exception as error:
            self._show_error(f"{explorer_wording(str(error))}")
            return False
        if self.error:
            self.error = ""
            self.status = "ready"
        return True

    def _show_error(self, message: str) -> None:
        self.error = message
        self.status = "error"
        self.log_message(message)

    def save_upload(self, name: str, content: bytes) -> Path:
        """Keep an uploaded photo in `UPLOAD_FOLDER` beside the session database under a name
        made from its sha256, so uploads of the same file name never replace each other (nor a
        photo a recorded capture points at); the same content is stored once."""
        from matview.core.io import MaterialError, atomic_path, image_size, plain_file_name

        content = bytes(content)
        if len(content) > MAX_UPLOAD_BYTES:
            raise MaterialError(f"upload {name!r}: {len(content):,} bytes, past the limit of {MAX_UPLOAD_BYTES:,} bytes "
                                "for a photo; nothing was stored")
        digest = hashlib.sha256(content).hexdigest()
        safe = re.sub(r"[^\w.-]", "_", Path(name).name) or "photo"
        target = Path(self.session_path).parent / UPLOAD_FOLDER / plain_file_name(f"{digest[:16]}-{safe}")  # cut if long
        if target.is_file():
            if hashlib.sha256(target.read_bytes()).hexdigest() == digest:
                return target
            raise FileExistsError(f"{target}: exists with other content; not replacing it")
        with atomic_path(target) as temporary:
            temporary.write_bytes(content)
            try:
                image_size(temporary)  # a photo, by its header: anything else is not stored
            except MaterialError:
                raise MaterialError(f"upload {name!r}: not an image OpenImageIO can read (by its content and its "
                                    "extension); nothing was stored") from None
        return target

    def use_uploads(self, files: list[tuple[str, bytes]]) -> list[Path]:
        """Save uploaded (name, content) photos (`save_upload`) and make them the input."""
        with self.logged("upload"):
            if not files:
                raise ValueError("nothing was uploaded")
            paths = [self.save_upload(name, content) for name, content in files[:2]]
        self.photos = [str(p) for p in paths]
        self.log_message(f"uploaded {', '.join(str(p) for p in paths)}")
        return paths

    def framing(self):
        """The `matview.core.framing.Framing` of the corners and white balance (ValueError for a bad value)."""
        from matview.core.framing import Framing

        return Framing(corners=tuple(self.corners) or None, white_balance=self.white_balance.strip() or None)

    def framed_photos(self, size: int) -> list:
        """The input photos as capture frames and loads them: linear (3, size, size) tensors."""
        from matview.capture import load_photos

        return load_photos(list(self.photos), self.parsed_variant, size, self.framing())

    def add_corner(self, x: float, y: float) -> None:
        """A click on the photo at (x, y) of its pixels: the fourth click sets `corners` (the
        photo is then rectified before capture); a fifth starts a new set."""
        from matview.core.framing import order_corners

        clicks = [] if len(self.corner_clicks) >= 4 else [list(point) for point in self.corner_clicks]
        clicks.append([float(x), float(y)])
        if len(clicks) < 4:
            self.corner_clicks = clicks
            if self.corners:
                self.corners = []
            return
        try:
            ordered = order_corners(clicks)
        except ValueError as error:
            self.corner_clicks = []
            self._show_error(str(error))
            return
        self.corner_clicks = [list(point) for point in ordered]
        self.corners = [round(value, 2) for point in ordered for value in point]
        self.log_message("rectifying the photo to the square of the corners "
                         + ", ".join(f"({x:.0f}, {y:.0f})" for x, y in ordered))

    def clear_corners(self) -> None:
        """No rectification: the photo is centre-cropped again."""
        self.corner_clicks = []
        self.corners = []

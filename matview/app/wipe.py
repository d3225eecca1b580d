"""The compare view's A/B wipe, drawn by the page: the input photo laid over the re-render and
clipped at the wipe line, so dragging the line moves it at the display's frame rate with no
image from the kernel. The kernel sends the two images once per compared estimate and learns
where the line is (for the slider, the state and the pixel readout) when the pointer rests for
`POINTER_REST_MS` or the button is released: each message to the kernel costs the page a
JupyterLab busy/idle round (measured: wipe 60 fps without messages, 27-33 with one every 100 ms).
"""

from __future__ import annotations

from collections.abc import Callable

import anywidget
import traitlets

POINTER_REST_MS = 150

_ESM = """
const POINTER_REST_MS = %(rest)d;
const QUIET_AFTER_DRAG_MS = 400;   // the kernel's echo of an older position does not pull the line back

function render({ model, el }) {
  el.classList.add("matview-wipe-view");
  const box = document.createElement("div");
  box.className = "matview-wipe-box";
  const under = document.createElement("img");   // the re-render, whole
  const over = document.createElement("img");    // the photo, left of the line
  const line = document.createElement("div");
  under.className = "matview-wipe-render";
  over.className = "matview-wipe-photo";
  line.className = "matview-wipe-line";
  for (const img of [under, over]) img.draggable = false;
  box.append(under, over, line);
  el.append(box);

  let position = model.get("position"), dragging = false, lastDrag = -Infinity;
  let resting = null, queued = false, frames = 0;
  const draw = () => {
    queued = false;
    over.style.clipPath = `inset(0 ${(100 * (1 - position)).toFixed(3)}%% 0 0)`;
    line.style.transform = `translateX(${(position * box.clientWidth - 1).toFixed(1)}px)`;
    frames += 1;
    el.dataset.frames = String(frames);
  };
  const redraw = () => { if (!queued) { queued = true; requestAnimationFrame(draw); } };
  const image = (img, name) => {
    const bytes = model.get(name);
    if (!bytes || !bytes.byteLength) { img.removeAttribute("src"); return; }
    const old = img.src;
    img.src = URL.createObjectURL(new Blob([bytes], { type: "image/png" }));
    if (old && old.startsWith("blob:")) URL.revokeObjectURL(old);
  };
  const size = () => {
    box.style.width = box.style.height = model.get("display_width") + "px";
    redraw();
  };

  const where = (event) => {
    const rect = box.getBoundingClientRect();
    const clamp = (x) => Math.min(Math.max(x, 0), 1);
    return { u: clamp((event.clientX - rect.left) / Math.max(rect.width, 1)),
             v: clamp((event.clientY - rect.top) / Math.max(rect.height, 1)) };
  };
  let last = null;   // the pointer's latest place, not yet told
  const send = () => {
    if (resting !== null) clearTimeout(resting);
    resting = null;
    if (last !== null) model.send({ type: "wipe", u: last.u, v: last.v, dragging: last.dragging });
    last = null;
  };
  const tell = (at) => {   // once the pointer rests
    last = at;
    if (resting !== null) clearTimeout(resting);
    resting = setTimeout(send, POINTER_REST_MS);
  };
  const move = (event, pressed) => {
    const at = where(event);
    if (pressed) {
      position = at.u;
      lastDrag = performance.now();
      redraw();
    }
    tell({ ...at, dragging: pressed });
  };
  // the page's own handlers (JupyterLab's cell selection and drag) have nothing to do here
  box.addEventListener("mousedown", (event) => {
    if (event.button !== 0) return;
    event.preventDefault();
    event.stopPropagation();
    dragging = true;
    move(event, true);
  });
  box.addEventListener("mousemove", (event) => {
    event.stopPropagation();
    move(event, dragging && (event.buttons & 1) === 1);
  });
  const release = () => {
    if (!dragging) return;
    dragging = false;
    send();
  };
  window.addEventListener("mouseup", release);

  model.on("change:position", () => {
    if (dragging || performance.now() - lastDrag < QUIET_AFTER_DRAG_MS) return;
    position = model.get("position");
    redraw();
  });
  model.on("change:photo", () => image(over, "photo"));
  model.on("change:render", () => image(under, "render"));
  model.on("change:display_width", size);
  image(over, "photo");
  image(under, "render");
  size();
  draw();
  return () => window.removeEventListener("mouseup", release);
}
export default { render };
""" % {"rest": POINTER_REST_MS}

_CSS = """
.matview-wipe-box { position: relative; line-height: 0; cursor: ew-resize; user-select: none;
                    contain: strict; will-change: transform; }  /* its own layer: a move repaints it alone */
.matview-wipe-box img { width: 100%; image-rendering: pixelated; }
.matview-wipe-photo { position: absolute; left: 0; top: 0; }
.matview-wipe-line { position: absolute; left: 0; top: 0; bottom: 0; width: 2px; background: white;
                     pointer-events: none; will-change: transform; }
"""


class WipeView(anywidget.AnyWidget):
    """`photo` (PNG) left of `position` (a fraction of the width), `render` (PNG, same size)
    right of it, shown `display_width` pixels wide. `on_pointer(u, v, dragging)` hears where the
    pointer is over it, (u, v) in [0, 1]² from the top left; a drag has moved the line to u."""

    _esm = _ESM
    _css = _CSS
    photo = traitlets.Bytes(b"").tag(sync=True)
    render = traitlets.Bytes(b"").tag(sync=True)
    position = traitlets.Float(0.5).tag(sync=True)
    display_width = traitlets.Int(256).tag(sync=True)

    def __init__(self, on_pointer: Callable[[float, float, bool], None], **kwargs):
        super().__init__(**kwargs)
        self._on_pointer = on_pointer
        self.on_msg(self._message)

    def _message(self, _widget, content: dict, _buffers) -> None:
        if isinstance(content, dict) and content.get("type") == "wipe":
            self._on_pointer(float(content["u"]), float(content["v"]), bool(content.get("dragging")))

"""Cards relit by the browser: one WebGL2 canvas per row of cards running the renderer's own
GGX shader (`matview/render/gl/ggx.glsl`), so dragging the light redraws in the page at the
display's frame rate and no frame travels from the kernel. The kernel sends a row's packed maps
(`matview.render.gl.renderer.packed_texels`: 16 bytes a pixel) only when a sampler step or a
pick changes them, and the light as three numbers when it moves for another reason (sliders,
orbit). A drag computes the light in the page with the explorer's own pointer rule
(`matview.app.state.light_angles_from_pointer`, ported below) and tells the kernel where the
pointer when it rests for `rest_ms` or the button is released: each message to the kernel costs
the page a JupyterLab busy/idle round (see matview.app.wipe), so a drag talks to it rarely.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from importlib import resources

import anywidget
import numpy as np
import traitlets

from matview.app.imaging import PICKED_FRAME, PLACEHOLDER_LEVEL
from matview.core.geometry import DEFAULT_CAMERA_DISTANCE, DISPLAY_GAMMA


_STRIP_FRAGMENT = """
// Tiles side by side: canvas pixel (x, y) shows tile x / size; the packed texture holds the
// tiles stacked by rows (tile t's top row is texel row t·size), as the live path packs them.
uniform usampler2D packed_maps;
uniform int size;
uniform int ready_mask;    // bit t: tile t has maps (else the flat placeholder)
uniform int picked;        // the picked tile (a frame around it), -1 for none
uniform vec3 light_pos;
uniform vec3 camera_pos;
uniform float exposure;
uniform float inv_gamma;
uniform vec3 placeholder;
uniform vec3 picked_rgb;
out vec4 color;

void main() {
    int x = int(gl_FragCoord.x);
    int row = size - 1 - int(gl_FragCoord.y);   // top row first
    int tile = x / size;
    ivec2 texel = ivec2(x - tile * size, row);
    int frame = max(1, size / 32);
    if (tile == picked && (texel.x < frame || texel.y < frame || texel.x >= size - frame || texel.y >= size - frame)) {
        color = vec4(picked_rgb, 1.0);
        return;
    }
    if (((ready_mask >> tile) & 1) == 0) {
        color = vec4(placeholder, 1.0);
        return;
    }
    vec3 diffuse, specular, normal;
    float roughness;
    unpack_maps(texelFetch(packed_maps, ivec2(texel.x, tile * size + texel.y), 0), diffuse, specular, normal, roughness);
    vec3 position = material_position(texel, size);
    vec3 wo = safe_normalize(camera_pos - position);
    vec3 shaded = shade_ggx(diffuse, specular, roughness, normal, safe_normalize(light_pos - position), wo);
    vec3 radiance = clamp(shaded * exposure, 0.0, 1.0);
    color = vec4(pow(radiance, vec3(inv_gamma)), 1.0);
}
"""

def _shader_source(name: str) -> str:
    """One of matview.render.gl's GLSL files (the same text the moderngl renderer compiles)."""
    return resources.files("matview.render.gl").joinpath(name).read_text(encoding="utf-8")


_HEADER = "#version 300 es\nprecision highp float;\nprecision highp int;\nprecision highp usampler2D;\n"

_ESM = """
const POINTER_REST_MS = %(rest)d;
const QUIET_AFTER_DRAG_MS = 400;   // the kernel's echo of an older pointer position does not pull the light back

// matview.app.state.light_angles_from_pointer and light_position
function lightAt(u, v, distance) {
  const x = 2 * u - 1, y = 1 - 2 * v;
  const radius = Math.min(Math.hypot(x, y), 1);
  const azimuth = Math.atan2(y, x);
  const elevation = Math.max(5, 90 * (1 - radius)) * Math.PI / 180;
  return [distance * Math.cos(elevation) * Math.cos(azimuth), distance * Math.cos(elevation) * Math.sin(azimuth),
          distance * Math.sin(elevation)];
}

function compile(gl, type, source) {
  const shader = gl.createShader(type);
  gl.shaderSource(shader, source);
  gl.compileShader(shader);
  if (!gl.getShaderParameter(shader, gl.COMPILE_STATUS)) throw new Error(gl.getShaderInfoLog(shader));
  return shader;
}

function render({ model, el }) {
  const canvas = document.createElement("canvas");
  canvas.className = "matview-relit-canvas";
  el.appendChild(canvas);
  const gl = canvas.getContext("webgl2", { antialias: false, preserveDrawingBuffer: false });
  if (!gl) {
    el.dataset.error = "no WebGL2";
    model.send({ type: "error", message: "this browser offers no WebGL2" });
    return;
  }
  const program = gl.createProgram();
  try {
    gl.attachShader(program, compile(gl, gl.VERTEX_SHADER, model.get("_vertex")));
    gl.attachShader(program, compile(gl, gl.FRAGMENT_SHADER, model.get("_fragment")));
    gl.linkProgram(program);
    if (!gl.getProgramParameter(program, gl.LINK_STATUS)) throw new Error(gl.getProgramInfoLog(program));
  } catch (error) {
    el.dataset.error = String(error);
    model.send({ type: "error", message: String(error) });
    return;
  }
  gl.useProgram(program);
  const uniform = (name) => gl.getUniformLocation(program, name);
  const texture = gl.createTexture();
  gl.bindTexture(gl.TEXTURE_2D, texture);
  gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_MIN_FILTER, gl.NEAREST);
  gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_MAG_FILTER, gl.NEAREST);
  gl.pixelStorei(gl.UNPACK_ALIGNMENT, 1);
  gl.uniform1i(uniform("packed_maps"), 0);

  let light = model.get("light");
  let dragging = false, lastDrag = -Infinity, pending = null, resting = null, queued = false;
  let frames = 0;

  const upload = () => {
    const size = model.get("size"), tiles = model.get("tiles");
    const view = model.get("packed");
    canvas.width = size * tiles;
    canvas.height = size;
    canvas.style.width = (model.get("display_pixels") * tiles) + "px";
    canvas.style.height = model.get("display_pixels") + "px";
    const bytes = view && view.byteLength !== undefined ? view : null;
    if (bytes && bytes.byteLength === size * size * tiles * 16) {
      const texels = new Uint32Array(bytes.buffer.slice(bytes.byteOffset, bytes.byteOffset + bytes.byteLength));
      gl.texImage2D(gl.TEXTURE_2D, 0, gl.RGBA32UI, size, size * tiles, 0, gl.RGBA_INTEGER, gl.UNSIGNED_INT, texels);
    } else {
      gl.texImage2D(gl.TEXTURE_2D, 0, gl.RGBA32UI, 1, 1, 0, gl.RGBA_INTEGER, gl.UNSIGNED_INT, new Uint32Array(4));
    }
  };
  const draw = () => {
    queued = false;
    const ready = model.get("ready");
    let mask = 0;
    ready.forEach((r, i) => { if (r) mask |= 1 << i; });
    gl.viewport(0, 0, canvas.width, canvas.height);
    gl.uniform1i(uniform("size"), model.get("size"));
    gl.uniform1i(uniform("ready_mask"), mask);
    gl.uniform1i(uniform("picked"), model.get("picked"));
    gl.uniform3fv(uniform("light_pos"), light);
    gl.uniform3fv(uniform("camera_pos"), [0, 0, model.get("camera_distance")]);
    gl.uniform1f(uniform("exposure"), model.get("exposure"));
    gl.uniform1f(uniform("inv_gamma"), 1 / model.get("gamma"));
    gl.uniform3fv(uniform("placeholder"), model.get("_placeholder"));
    gl.uniform3fv(uniform("picked_rgb"), model.get("_picked_rgb"));
    gl.drawArrays(gl.TRIANGLES, 0, 3);
    frames += 1;
    el.dataset.frames = String(frames);
    el.dataset.ready = String(mask);   // which tiles showed maps (tests and benchmarks read it)
  };
  const redraw = () => { if (!queued) { queued = true; requestAnimationFrame(draw); } };
  // (height, width, 4) RGBA bytes of a fresh frame, top row first (the drawing buffer is not
  // kept between frames, so tests read it here, in the task that draws)
  canvas.matviewPixels = () => {
    draw();
    const pixels = new Uint8Array(canvas.width * canvas.height * 4);
    gl.readPixels(0, 0, canvas.width, canvas.height, gl.RGBA, gl.UNSIGNED_BYTE, pixels);
    const rows = [];
    for (let y = canvas.height - 1; y >= 0; y--) rows.push(...pixels.subarray(y * canvas.width * 4, (y + 1) * canvas.width * 4));
    return rows;
  };

  const where = (event) => {
    const rect = canvas.getBoundingClientRect();
    const tiles = model.get("tiles");
    const x = Math.min(Math.max((event.clientX - rect.left) / Math.max(rect.width, 1), 0), 1 - 1e-9) * tiles;
    const tile = Math.floor(x);
    return { tile, u: x - tile, v: Math.min(Math.max((event.clientY - rect.top) / Math.max(rect.height, 1), 0), 1) };
  };
  const distance = () => Math.hypot(light[0], light[1], light[2]) || %(distance)s;
  const send = (kind, at) => {
    if (resting !== null) clearTimeout(resting);
    resting = null;
    pending = null;
    model.send({ type: "pointer", kind, tile: at.tile, u: at.u, v: at.v });
  };
  // the other rows of the same explorer follow a drag at once, not at the kernel's echo
  const scope = () => el.closest(".matview-explorer") || document;
  const moveLight = (at) => {
    light = lightAt(at.u, at.v, distance());
    lastDrag = performance.now();
    redraw();
    scope().dispatchEvent(new CustomEvent("matview-relit-light", { detail: { light, source: canvas } }));
  };
  const onShared = (event) => {
    if (event.detail.source === canvas) return;
    light = event.detail.light;
    lastDrag = performance.now();
    redraw();
  };
  let sharedScope = null;
  const listenShared = () => {
    if (sharedScope !== null) return;
    sharedScope = scope();
    sharedScope.addEventListener("matview-relit-light", onShared);
  };
  requestAnimationFrame(listenShared);   // once the element is in the page
  const onDown = (event) => {
    if (event.button !== 0) return;
    listenShared();
    event.preventDefault();
    dragging = true;
    const at = where(event);
    moveLight(at);
    send("mousedown", at);
  };
  const onMove = (event) => {
    if (!dragging) return;
    if (!(event.buttons & 1)) { onUp(event); return; }
    const at = where(event);
    moveLight(at);
    pending = at;   // told once the pointer rests
    if (resting !== null) clearTimeout(resting);
    resting = setTimeout(() => { if (pending !== null) send("mousemove", pending); }, POINTER_REST_MS);
  };
  const onUp = (event) => {
    if (!dragging) return;
    dragging = false;
    lastDrag = performance.now();
    if (pending !== null) send("mousemove", pending);
  };
  const onDouble = (event) => { event.preventDefault(); model.send({ type: "pointer", kind: "dblclick", ...where(event) }); };
  const onWheel = (event) => { event.preventDefault(); model.send({ type: "pointer", kind: "wheel", deltaY: event.deltaY, ...where(event) }); };
  canvas.addEventListener("mousedown", onDown);
  window.addEventListener("mousemove", onMove);
  window.addEventListener("mouseup", onUp);
  canvas.addEventListener("dblclick", onDouble);
  canvas.addEventListener("wheel", onWheel, { passive: false });
  const fromKernel = () => {
    if (dragging || performance.now() - lastDrag < QUIET_AFTER_DRAG_MS) return;
    light = model.get("light");
    redraw();
  };
  const reload = () => { upload(); redraw(); };
  model.on("change:packed", reload);
  model.on("change:size", reload);
  model.on("change:tiles", reload);
  model.on("change:light", fromKernel);
  for (const name of ["ready", "picked", "camera_distance", "exposure", "gamma", "display_pixels"]) model.on("change:" + name, redraw);
  reload();
  return () => {
    window.removeEventListener("mousemove", onMove);
    window.removeEventListener("mouseup", onUp);
    if (sharedScope !== null) sharedScope.removeEventListener("matview-relit-light", onShared);
  };
}
export default { render };
"""


class RelitStrip(anywidget.AnyWidget):
    """A row of `tiles` cards of `size`² maps drawn by the browser under the point light `light`
    (3,), seen from (0, 0, camera_distance), shown `display_pixels` wide per card.

    `on_pointer(event)` hears {"kind": "mousedown"|"mousemove"|"dblclick"|"wheel", "tile",
    "u", "v" (pointer on that card, [0, 1]² from its top-left), "deltaY" (wheel)}; a drag has
    already moved the light in the page when it arrives. `frames` in the element's dataset
    counts the frames drawn (benchmarks and tests read it)."""

    _esm = traitlets.Unicode("").tag(sync=True)
    _css = traitlets.Unicode(".matview-relit-canvas { display: block; cursor: crosshair; }").tag(sync=True)
    _vertex = traitlets.Unicode("").tag(sync=True)
    _fragment = traitlets.Unicode("").tag(sync=True)
    _placeholder = traitlets.List(traitlets.Float(), default_value=[PLACEHOLDER_LEVEL / 255.0] * 3).tag(sync=True)
    _picked_rgb = traitlets.List(traitlets.Float(), default_value=[float(c) / 255.0 for c in PICKED_FRAME]).tag(sync=True)
    packed = traitlets.Bytes(b"").tag(sync=True)
    size = traitlets.Int(1).tag(sync=True)
    tiles = traitlets.Int(1).tag(sync=True)
    ready = traitlets.List(traitlets.Bool()).tag(sync=True)
    picked = traitlets.Int(-1).tag(sync=True)
    light = traitlets.List(traitlets.Float(), default_value=[0.0, 0.0, DEFAULT_CAMERA_DISTANCE]).tag(sync=True)
    camera_distance = traitlets.Float(DEFAULT_CAMERA_DISTANCE).tag(sync=True)
    exposure = traitlets.Float(1.0).tag(sync=True)
    gamma = traitlets.Float(DISPLAY_GAMMA).tag(sync=True)
    display_pixels = traitlets.Int(192).tag(sync=True)

    def __init__(self, tiles: int, display_pixels: int, on_pointer: Callable[[dict], None],
                 on_error: Callable[[str], None] | None = None, rest_ms: int = 150):
        super().__init__(_esm=_ESM % {"rest": rest_ms, "distance": DEFAULT_CAMERA_DISTANCE}, _vertex=_HEADER + _shader_source("fullscreen.vert.glsl"),
                         _fragment=_HEADER + _shader_source("ggx.glsl") + _shader_source("packed.glsl") + _STRIP_FRAGMENT, tiles=tiles,
                         display_pixels=display_pixels, ready=[False] * tiles)
        self._on_pointer, self._on_error = on_pointer, on_error
        self.on_msg(self._message)

    def show(self, maps: Sequence[np.ndarray | None], picked: int = -1) -> None:
        """Draw `maps` ((10, S, S) float32 each, None: a placeholder), one per tile in order."""
        from matview.render.gl.renderer import packed_texels  # torch: imported once maps exist

        present = [m for m in maps if m is not None]
        size = present[0].shape[-1] if present else 1
        stack = np.stack([m if m is not None else np.zeros((10, size, size), np.float32) for m in maps])
        texels = packed_texels(stack)
        with self.hold_sync():
            self.size, self.tiles = size, len(maps)
            self.packed = texels.tobytes()
            self.ready = [m is not None for m in maps]
            self.picked = picked

    def _message(self, _widget, content: dict, _buffers) -> None:
        if not isinstance(content, dict):
            return
        if content.get("type") == "pointer":
            self._on_pointer(content)
        elif content.get("type") == "error" and self._on_error is not None:
            self._on_error(str(content.get("message")))

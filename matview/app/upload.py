"""Photo uploads in chunks, so a photo of any size up to the explorer's limit arrives.

ipywidgets' FileUpload sends a file in one message, and a message over the server's websocket
limit (tornado's 10 MiB, in JupyterLab and Voilà alike) closes the connection: a 27 MB phone PNG
never arrived and nothing said so. `ChunkedUpload` reads the chosen files in the page and sends
them `CHUNK_BYTES` at a time, each chunk acknowledged by the kernel before the next (so the page
shows true progress and a kernel that stops answering is reported); a file over `max_bytes` is
refused in the page before anything is sent, with the limit in the message.
"""

from __future__ import annotations

from collections.abc import Callable

import anywidget
import traitlets

CHUNK_BYTES = 2 << 20  # well under tornado's websocket_max_message_size (10 MiB)
ACK_TIMEOUT_MS = 60_000

_ESM = """
const CHUNK = %(chunk)d;
const ACK_TIMEOUT_MS = %(timeout)d;
const mb = (bytes) => (bytes / 1048576).toFixed(bytes < 10485760 ? 1 : 0) + " MiB";

function render({ model, el }) {
  const input = document.createElement("input");
  input.type = "file";
  input.multiple = true;
  input.style.display = "none";
  const button = document.createElement("button");
  button.className = "jupyter-widgets jupyter-button widget-button matview-upload-button";
  const note = document.createElement("span");
  note.className = "matview-upload-note";
  const refresh = () => {
    input.accept = model.get("accept");
    button.textContent = "\\u2b06 " + model.get("description");
    button.title = model.get("tooltip");
  };
  refresh();
  model.on("change:description change:tooltip change:accept", refresh);
  button.addEventListener("click", () => input.click());

  let waiting = null;   // [resolve, reject] of the answer awaited
  model.on("msg:custom", (msg) => {
    if (msg && msg.kind === "ack" && waiting) {
      const [resolve, reject] = waiting;
      waiting = null;
      msg.error ? reject(new Error(msg.error)) : resolve(msg);
    }
  });
  const ask = (content, buffers) => new Promise((resolve, reject) => {
    const timer = setTimeout(() => { waiting = null; reject(new Error("the kernel stopped answering: upload abandoned")); },
                             ACK_TIMEOUT_MS);
    waiting = [(m) => { clearTimeout(timer); resolve(m); }, (e) => { clearTimeout(timer); reject(e); }];
    model.send(content, undefined, buffers);
  });

  input.addEventListener("change", async () => {
    const files = Array.from(input.files || []).slice(0, model.get("max_files"));
    input.value = "";
    if (!files.length) return;
    const limit = model.get("max_bytes");
    const big = files.find((f) => f.size > limit);
    if (big) {
      const message = `${big.name}: ${mb(big.size)}, more than the ${mb(limit)} a photo may have; nothing was uploaded`;
      note.textContent = message;
      model.send({ kind: "refused", message });
      return;
    }
    const id = `${Date.now()}-${Math.random().toString(16).slice(2)}`;
    const total = files.reduce((sum, f) => sum + f.size, 0);
    let sent = 0;
    button.disabled = true;
    el.dataset.state = "uploading";
    try {
      await ask({ kind: "begin", id, files: files.map((f) => ({ name: f.name, size: f.size })) });
      for (let index = 0; index < files.length; index++) {
        const file = files[index];
        for (let offset = 0; offset < file.size; offset += CHUNK) {
          const buffer = await file.slice(offset, offset + CHUNK).arrayBuffer();
          await ask({ kind: "chunk", id, index, offset }, [buffer]);
          sent += buffer.byteLength;
          note.textContent = `uploading ${file.name}: ${mb(sent)} of ${mb(total)}`;
        }
      }
      note.textContent = `checking ${files.map((f) => f.name).join(", ")}…`;
      await ask({ kind: "end", id });
      note.textContent = "";
      el.dataset.state = "done";
    } catch (error) {
      note.textContent = `upload failed: ${error.message || error}`;
      el.dataset.state = "failed";
    } finally {
      button.disabled = false;
    }
  });
  el.append(button, input, note);
}
export default { render };
"""

_CSS = """
.matview-upload-note { margin-left: 6px; font-size: 12px; color: #555; }
"""


class ChunkedUpload(anywidget.AnyWidget):
    """An upload button: `on_upload([(name, bytes), …])` once the chosen files (at most
    `max_files`) have all arrived; what went wrong (a file over `max_bytes`, refused in the page;
    an upload cut short) goes to `on_error(message)`. An error `on_upload` raises is shown beside
    the button too."""

    _esm = traitlets.Unicode(_ESM % {"chunk": CHUNK_BYTES, "timeout": ACK_TIMEOUT_MS}).tag(sync=True)
    _css = traitlets.Unicode(_CSS).tag(sync=True)
    description = traitlets.Unicode("Upload photo").tag(sync=True)
    tooltip = traitlets.Unicode("").tag(sync=True)
    accept = traitlets.Unicode("image/*").tag(sync=True)
    max_bytes = traitlets.Int(256 << 20).tag(sync=True)
    max_files = traitlets.Int(2).tag(sync=True)

    def __init__(self, on_upload: Callable[[list[tuple[str, bytes]]], None],
                 on_error: Callable[[str], None] | None = None, **kwargs):
        super().__init__(**kwargs)
        self._on_upload = on_upload
        self._on_error = on_error or (lambda message: None)
        self._upload: dict | None = None
        self.on_msg(self._message)

    def _message(self, _widget, content: dict, buffers) -> None:
        if not isinstance(content, dict):
            return
        kind = content.get("kind")
        if kind == "refused":
            self._on_error(str(content.get("message", "upload refused")))
            return
        try:
            self._receive(kind, content, buffers)
        except Exception as error:  # the page shows it beside the button
            self._upload = None
            message = str(error) or type(error).__name__
            if kind != "end":  # on_upload reports its own errors
                self._on_error(f"upload failed: {message}")
            self.send({"kind": "ack", "error": message})
            return
        self.send({"kind": "ack"})

    def _receive(self, kind: str, content: dict, buffers) -> None:
        if kind == "begin":
            files = [(str(item["name"]), int(item["size"])) for item in content.get("files", [])][:self.max_files]
            too_big = [f"{name}: {size:,} bytes" for name, size in files if size > self.max_bytes]
            if too_big:
                raise ValueError(f"{', '.join(too_big)}, past the limit of {self.max_bytes:,} bytes for a photo")
            self._upload = {"id": content.get("id"), "files": files, "parts": [bytearray() for _ in files]}
            return
        upload = self._upload
        if upload is None or content.get("id") != upload["id"]:
            raise ValueError("an upload the kernel does not know of (started before a restart?): choose the file again")
        if kind == "chunk":
            index, offset = int(content["index"]), int(content["offset"])
            part = upload["parts"][index]
            if offset != len(part) or not buffers:
                raise ValueError(f"{upload['files'][index][0]}: a chunk out of order")
            part.extend(bytes(buffers[0]))
            if len(part) > upload["files"][index][1]:
                raise ValueError(f"{upload['files'][index][0]}: more bytes than the file has")
        elif kind == "end":
            self._upload = None
            short = [name for (name, size), part in zip(upload["files"], upload["parts"]) if len(part) != size]
            if short:
                raise ValueError(f"{', '.join(short)}: did not arrive whole")
            self._on_upload([(name, bytes(part)) for (name, _), part in zip(upload["files"], upload["parts"])])
        else:
            raise ValueError(f"unknown upload message {kind!r}")

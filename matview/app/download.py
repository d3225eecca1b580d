"""A download link whose file comes through the widget's own connection to the kernel.

A link to the server's file URL worked in JupyterLab (`/files/…`) but not in the standalone app:
Voilà serves files only under `/voila/files/`, only those its allowlist names (images), and
without asking for the token. `DownloadLink` needs no file server: a click asks the kernel for
the file, which sends it as one binary message (kernel → page has no size limit), and the page
saves it under its name. It works for exports outside the served folder too.
"""

from __future__ import annotations

import os
from pathlib import Path

import anywidget
import traitlets

_ESM = """
function render({ model, el }) {
  const link = document.createElement("a");
  link.className = "matview-download";
  link.href = "#";
  const note = document.createElement("span");
  note.className = "matview-download-note";
  const refresh = () => {
    link.textContent = model.get("label");
    link.title = model.get("filename");
    el.style.display = model.get("filename") ? "" : "none";
  };
  refresh();
  model.on("change:label change:filename", refresh);
  link.addEventListener("click", (event) => {
    event.preventDefault();
    note.textContent = " preparing…";
    model.send({ kind: "download", filename: model.get("filename") });
  });
  model.on("msg:custom", (msg, buffers) => {
    if (!msg || msg.kind !== "file") return;
    if (msg.error) { note.textContent = ` download failed: ${msg.error}`; return; }
    const url = URL.createObjectURL(new Blob(buffers, { type: msg.type || "application/octet-stream" }));
    const save = document.createElement("a");
    save.href = url;
    save.download = msg.name;
    save.style.display = "none";
    document.body.appendChild(save);
    save.click();
    save.remove();
    setTimeout(() => URL.revokeObjectURL(url), 60000);
    note.textContent = "";
    el.dataset.downloads = String(Number(el.dataset.downloads || 0) + 1);
  });
  el.append(link, note);
}
export default { render };
"""

_CSS = """
a.matview-download { color: #1a5fb4; text-decoration: underline; cursor: pointer; }
.matview-download-note { color: #555; }
"""


class DownloadLink(anywidget.AnyWidget):
    """`link.path = Path(...)`: a link in the page that saves that file (named `filename`)."""

    _esm = traitlets.Unicode(_ESM).tag(sync=True)
    _css = traitlets.Unicode(_CSS).tag(sync=True)
    label = traitlets.Unicode("").tag(sync=True)
    filename = traitlets.Unicode("").tag(sync=True)
    path = traitlets.Unicode("")  # kernel side only: the page names a download, never a path

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.on_msg(self._message)

    @traitlets.observe("path")
    def _path_changed(self, change) -> None:
        name = Path(change.new).name if change.new else ""
        with self.hold_sync():
            self.filename = name
            self.label = f"download {name}" if name else ""

    def _message(self, _widget, content: dict, _buffers) -> None:
        if not isinstance(content, dict) or content.get("kind") != "download":
            return
        path = Path(self.path)
        if not self.path or content.get("filename") != path.name:
            self.send({"kind": "file", "error": "that export is no longer the one shown; pick again"})
            return
        try:
            data = path.read_bytes()
        except OSError as error:
            self.send({"kind": "file", "error": f"{path}: {error.strerror or error}"})
            return
        kind = "application/zip" if path.suffix == ".zip" else "application/octet-stream"
        self.send({"kind": "file", "name": path.name, "type": kind, "size": len(data)}, buffers=[data])

    def __repr__(self) -> str:  # the path, not the widget's whole state
        return f"DownloadLink({os.fspath(self.path)!r})"

"""Keyboard shortcuts for the explorer that never take keys from its text fields.

ipyevents' key events focus their source on mouseenter and take every key on the page while
the pointer is over it, so typing a photo path with the pointer resting on the cards went to
the shortcuts. With `KeyboardShortcuts` a key counts as a shortcut only after a click on the
explorer (a card or a large view; it also takes the focus) and until a click elsewhere, and
never while a text field, menu or slider has the focus.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable

import anywidget
import traitlets

ROOT_CLASS = "matview-explorer"

_ESM = """
// Elements whose keys are their own: text entry, menus, sliders (their arrows move them).
const OWN_KEYS = "input, textarea, select, [contenteditable=''], [contenteditable='true'], [role='slider']";

const registry = (window.__matviewShortcuts = window.__matviewShortcuts || new Map());

function render({ model, el }) {
  let root = null;
  let tries = 0;
  // Armed by a press on the explorer outside its own-key elements, disarmed by a press
  // anywhere else or by focus entering a text field: JupyterLab may move the focus to its
  // notebook after a click (later still on a loaded machine), and the keys typed next are
  // still meant for the explorer.
  let armed = false;
  const ownsKeys = (target) => Boolean(target && target.closest && target.closest(OWN_KEYS));
  const shown = () => root.isConnected && root.getClientRects().length > 0;
  const forExplorer = (event) => root.contains(event.target) || (armed && shown());
  const onKey = (event) => {
    if (!forExplorer(event) || ownsKeys(event.target) || event.ctrlKey || event.metaKey || event.altKey) return;
    if (event.target.closest && event.target.closest("button") && (event.key === "Enter" || event.key === " ")) return;
    if (!model.get("shortcut_keys").includes(event.key)) return;
    model.send({ type: "keydown", key: event.key });
    event.preventDefault();
    event.stopPropagation();   // JupyterLab handles its shortcuts when the event reaches the document
  };
  const focusRoot = () => {
    const active = document.activeElement;
    if (!(active && root.contains(active) && active !== root && ownsKeys(active))) root.focus({ preventScroll: true });
  };
  const onPress = (event) => {
    if (!root.contains(event.target)) { armed = false; return; }
    armed = !ownsKeys(event.target);
    if (armed && !(event.target.closest && event.target.closest("button"))) {
      // the cards cancel mousedown's default, which would focus; JupyterLab's notebook may focus
      // itself after this handler (its own mousedown handling), so focus again once it has run
      focusRoot();
      setTimeout(focusRoot, 0);
    }
  };
  const onFocusIn = (event) => { if (ownsKeys(event.target)) armed = false; };
  const attach = () => {
    root = el.closest("." + model.get("root_class"));
    if (root === null) {
      if (tries++ < 600) requestAnimationFrame(attach);   // not in the page yet
      return;
    }
    if (!root.hasAttribute("tabindex")) root.setAttribute("tabindex", "-1");
    // one set of listeners per explorer: a view rendered again (JupyterLab may re-create the
    // views of an output) replaces the earlier one's, so no key is sent twice
    const previous = registry.get(root);
    if (previous) previous();
    registry.set(root, detach);
    window.addEventListener("keydown", onKey, true);
    window.addEventListener("mousedown", onPress, true);
    window.addEventListener("focusin", onFocusIn, true);
  };
  const detach = () => {
    window.removeEventListener("keydown", onKey, true);
    window.removeEventListener("mousedown", onPress, true);
    window.removeEventListener("focusin", onFocusIn, true);
    if (root !== null && registry.get(root) === detach) registry.delete(root);
  };
  attach();
  return detach;
}
export default { render };
"""

_CSS = f".{ROOT_CLASS}:focus {{ outline: none; }}"


class KeyboardShortcuts(anywidget.AnyWidget):
    """Calls `on_key({"type": "keydown", "key": KEY})` for each of `keys` pressed after a click
    on the nearest `.matview-explorer` ancestor of this (invisible) widget and before a click
    elsewhere, unless a text field, menu or slider has the focus."""

    _esm = traitlets.Unicode(_ESM).tag(sync=True)
    _css = traitlets.Unicode(_CSS).tag(sync=True)
    shortcut_keys = traitlets.List(traitlets.Unicode()).tag(sync=True)
    root_class = traitlets.Unicode(ROOT_CLASS).tag(sync=True)

    def __init__(self, keys: Iterable[str], on_key: Callable[[dict], None]):
        super().__init__(shortcut_keys=list(keys))
        self.layout.display = "none"
        self._on_key = on_key
        self.on_msg(self._message)

    def _message(self, _widget, content: dict, _buffers) -> None:
        if isinstance(content, dict) and content.get("type") == "keydown" and content.get("key") in self.shortcut_keys:
            self._on_key(content)

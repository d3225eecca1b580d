"""The Voilà server `matview explore --app` runs (`python -m matview.cli.voila_server NOTEBOOK …`):
Voilà's own, with what a standalone Voilà leaves open closed.

- A token: without one, any page or program that can reach the port drives the explorer (and each
  page load starts a kernel). `matview explore --app` asks for a generated token (`--token`); the
  URL Voilà prints carries it, and the browser opened here is sent to that URL (through a
  temporary file only the user can read, as JupyterLab does, so the token is not on a command line).
  A request with neither the token nor the cookie it sets is refused (403), not sent to a login page.
- The Host check: standalone Voilà sets `allow_remote_access=True`, which accepts any `Host:` header,
  so a web page could reach the server by DNS rebinding. Here a server on a loopback address
  answers only requests addressed to localhost or a loopback IP (403 otherwise); a server bound to
  another address accepts other hosts, but only with a token: without one it refuses to start.
- Idle kernels are culled (`MappingKernelManager.cull_idle_timeout`, set by `matview explore --app`)
  and tracebacks are not sent to the page (`VoilaConfiguration.show_tracebacks=False`).
"""

from __future__ import annotations

import inspect
import os
import tempfile
import threading
import webbrowser
from html import escape
from pathlib import Path
from urllib.parse import quote
from urllib.request import pathname2url

from jupyter_server.auth.identity import IdentityProvider, PasswordIdentityProvider, User
from tornado import web
from traitlets import Type
from voila.app import Voila

from matview.cli.server import LOOPBACK_NAMES, is_loopback


class TokenIdentityProvider(PasswordIdentityProvider):
    """Voilà's identity provider, but a request that brings neither the token nor the cookie a
    request with the token sets is answered 403 rather than redirected to a login page (the URL
    with the token is the only way in). Handlers open to everyone (`allow_unauthenticated`) stay
    open; with no token configured, nothing changes."""

    async def get_user(self, handler: web.RequestHandler) -> User | None:
        user = super().get_user(handler)
        if inspect.isawaitable(user):
            user = await user
        method = getattr(handler, (handler.request.method or "").lower(), None)
        if user is None and self.auth_enabled and not getattr(method, "__allow_unauthenticated", False):
            raise web.HTTPError(403, "this explorer needs the token of the URL it printed")
        return user


class ExplorerVoila(Voila):
    """Voilà with a Host check on loopback, no token-less non-local bind, 403 without the token,
    and the token in the URL the browser opens."""

    identity_provider_class = Type(default_value=TokenIdentityProvider, klass=IdentityProvider, config=True,
                                   help="The identity provider class to use (default: 403 without the token).")

    def init_settings(self) -> dict:
        settings = super().init_settings()
        local = is_loopback(self.ip)
        if not local and not self.identity_provider.token:
            self.log.critical(f"refusing to serve {self.ip} without a token: every machine that reaches it could drive "
                              "the explorer; drop --Voila.token= (a token is generated) or serve 127.0.0.1")
            self.exit(2)
        settings["allow_remote_access"] = not local  # False: requests must name localhost or a loopback IP
        settings["local_hostnames"] = list(LOOPBACK_NAMES)
        return settings

    def launch_browser(self) -> None:
        token = self.identity_provider.token
        if not token:
            return super().launch_browser()
        try:
            browser = webbrowser.get(self.browser or None)
        except webbrowser.Error as error:
            self.log.warning(f"No web browser found: {error}.")
            return None
        url = f"{self.connection_url.rstrip('/')}{self.base_url}?token={quote(token)}"
        descriptor, page = tempfile.mkstemp(suffix=".html", prefix="matview-app-")  # mode 0600: only the user reads it
        self._browser_page = page
        with os.fdopen(descriptor, "w", encoding="utf-8") as handle:
            handle.write(f'<!DOCTYPE html><meta http-equiv="refresh" content="0;url={escape(url)}">'
                         f'<p><a href="{escape(url)}">matview explorer</a></p>\n')
        threading.Thread(target=lambda: browser.open("file:" + pathname2url(str(Path(page))), new=self.webbrowser_open_new),
                         daemon=True).start()
        return None

    def stop(self) -> None:
        page = getattr(self, "_browser_page", None)
        if page is not None:
            Path(page).unlink(missing_ok=True)
        super().stop()


main = ExplorerVoila.launch_instance

if __name__ == "__main__":
    main()

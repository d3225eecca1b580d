"""`matview explore --app`: the Voilà command line and the notebook it serves (the browser test
drives the served page)."""

from __future__ import annotations

import argparse
import json
import re
import subprocess
import sys
import time
import urllib.error
import urllib.request
from pathlib import Path

from tests import lab_harness as lab_tools
import pytest

from matview.app.state import read_saved_settings
from matview.cli import main
from matview.cli.explore_app import APP_NOTEBOOK_NAME, CULL_IDLE_S

PHOTO = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "photos" / "henzler-0231.jpg"


def test_app_command_serves_the_regenerated_app_notebook_with_voila(tmp_path, capsys):
    assert main(["explore", "--app", str(PHOTO), "--dir", str(tmp_path), "--port", "8877", "--no-browser",
                 "--print-command", "--jupyter-arg=--Voila.port_retries=0"]) == 0
    command = capsys.readouterr().out.split()
    notebook = tmp_path / APP_NOTEBOOK_NAME
    assert command[:4] == [sys.executable, "-m", "matview.cli.voila_server", str(notebook)]
    assert "--port=8877" in command and "--Voila.ip=127.0.0.1" in command and "--no-browser" in command
    assert "--token" in command and command[-1] == "--Voila.port_retries=0"          # a token on loopback too
    assert "--VoilaConfiguration.show_tracebacks=False" in command
    assert f"--MappingKernelManager.cull_idle_timeout={CULL_IDLE_S}" in command
    cells = json.loads(notebook.read_text())["cells"]
    assert [cell["cell_type"] for cell in cells] == ["markdown", "code"]
    assert "Explorer(**env_settings())" in "".join(cells[1]["source"])
    assert read_saved_settings(tmp_path)["photos"] == [str(PHOTO.resolve())]   # the one record of the photo
    assert not (tmp_path / "explorer.ipynb").exists()

    assert main(["explore", "--app", "--dir", str(tmp_path), "--ip", "0.0.0.0", "--print-command"]) == 0
    command = capsys.readouterr().out.split()
    assert "--token" in command and "--no-browser" not in command     # other machines need the token; a browser opens
    assert json.loads(notebook.read_text())["cells"][1] == cells[1]   # regenerated, the same app cell
    assert read_saved_settings(tmp_path)["photos"] == [str(PHOTO.resolve())]   # no PHOTO: the current one stays


def test_app_command_refuses_a_missing_photo(tmp_path, capsys):
    assert main(["explore", "--app", str(tmp_path / "nope.png"), "--dir", str(tmp_path), "--print-command"]) == 1
    assert "nope.png" in capsys.readouterr().err   # the error matview capture gives, naming the file
    assert not (tmp_path / APP_NOTEBOOK_NAME).exists()


# --- issue 27, defect 5: the app's HTTP surface -------------------------------------------------------

REPO = Path(__file__).resolve().parents[2]
NOTEBOOK = {"cells": [{"cell_type": "code", "execution_count": None, "id": "a", "metadata": {}, "outputs": [],
                       "source": ["print(6 * 7)"]},
                      {"cell_type": "code", "execution_count": None, "id": "b", "metadata": {}, "outputs": [],
                       "source": ["raise RuntimeError('/srv/matview-secret-path')"]}],
            "metadata": {"kernelspec": {"display_name": "Python 3", "language": "python", "name": "python3"}},
            "nbformat": 4, "nbformat_minor": 5}


class NoRedirect(urllib.request.HTTPRedirectHandler):
    def redirect_request(self, *args, **kwargs):
        return None


def fetch(url: str, host: str | None = None) -> tuple[int, str]:
    request = urllib.request.Request(url, headers={"Host": host} if host else {})
    try:
        with urllib.request.build_opener(NoRedirect).open(request, timeout=60) as response:
            return response.status, response.read().decode("utf-8", "replace")
    except urllib.error.HTTPError as error:
        return error.code, ""


@pytest.fixture
def served(tmp_path):
    """`matview explore --app`'s own server command line, serving a two-cell notebook (no explorer
    kernel: fast) with kernels culled after 2 idle seconds; yields (url, token, log path)."""
    from matview.cli import explore_app

    port = lab_tools.free_port()
    args = argparse.Namespace(photo=None, dir=tmp_path, port=port, ip="127.0.0.1", model=None, no_browser=True,
                              jupyter_args=["--Voila.port_retries=0", "--MappingKernelManager.cull_idle_timeout=2",
                                            "--MappingKernelManager.cull_interval=1"])
    command, _, notebook = explore_app.prepare(args)
    notebook.write_text(json.dumps(NOTEBOOK))
    root = tmp_path / "jupyter"
    env = lab_tools.hermetic_env(root, {"PYTHONPATH": str(REPO)})
    log_path = root / "server.log"
    with open(log_path, "wb") as log:
        process = subprocess.Popen(command, cwd=tmp_path, env=env, stdout=log, stderr=subprocess.STDOUT,
                                   start_new_session=True)
        try:
            token = wait_for(lambda: re.search(r"\?token=([0-9a-f]+)", log_path.read_text()), 60, log_path, process)[1]
            yield f"http://127.0.0.1:{port}", token, log_path
        finally:
            lab_tools.stop(process)


def wait_for(condition, seconds, log_path, process=None):
    deadline = time.monotonic() + seconds
    while not (found := condition()):
        if process is not None and process.poll() is not None or time.monotonic() > deadline:
            raise AssertionError(f"timed out; server log:\n{log_path.read_text()[-3000:]}")
        time.sleep(0.2)
    return found


def test_the_app_wants_its_token_and_a_local_host_and_culls_idle_kernels(served):
    url, token, log_path = served
    for page in (f"{url}/", f"{url}/?token=wrong"):
        status, body = fetch(page)
        assert status == 403 and "kernel" not in body.lower(), (page, status)      # refused: no page, no kernel id
    assert fetch(f"{url}/?token={token}", host="evil.example")[0] == 403                # DNS rebinding
    assert fetch(f"{url}/?token={token}", host=f"evil.example:{url.rsplit(':', 1)[1]}")[0] == 403
    assert "Kernel started" not in log_path.read_text()                                 # none of these started one
    status, body = fetch(f"{url}/?token={token}", host=f"localhost:{url.rsplit(':', 1)[1]}")
    assert status == 200 and "42" in body
    assert "/srv/matview-secret-path" not in body and "Traceback" not in body            # no tracebacks
    kernel = re.search(r'"kernelId": "([0-9a-f-]+)"', body)[1]
    assert fetch(f"{url}/api/kernels/{kernel}?token={token}")[0] == 200
    wait_for(lambda: f"Kernel shutdown: {kernel}" in log_path.read_text(), 30, log_path)   # culled when idle
    wait_for(lambda: fetch(f"{url}/api/kernels/{kernel}?token={token}")[0] == 404, 10, log_path)


def test_a_non_local_bind_without_a_token_is_refused(tmp_path, capsys):
    assert main(["explore", "--app", "--dir", str(tmp_path), "--ip", "0.0.0.0", "--print-command",
                 "--jupyter-arg=--Voila.token="]) == 1
    assert "--ip 0.0.0.0 without a token" in capsys.readouterr().err
    notebook = tmp_path / "nb.ipynb"
    notebook.write_text(json.dumps(NOTEBOOK))
    server = subprocess.run([sys.executable, "-m", "matview.cli.voila_server", str(notebook), "--Voila.ip=0.0.0.0",
                             f"--port={lab_tools.free_port()}", "--no-browser", "--Voila.token="], cwd=tmp_path,
                            env=lab_tools.hermetic_env(tmp_path / "jupyter", {"PYTHONPATH": str(REPO)}),
                            capture_output=True, text=True, timeout=120)
    assert server.returncode == 2 and "refusing to serve 0.0.0.0 without a token" in server.stderr

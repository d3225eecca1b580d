"""Fault tests (issue 12): full disks, decompression bombs, interrupted captures, foreign and
concurrent session databases, hostile config.json files and bad CLI arguments.

Full-disk tests mount a small tmpfs (the machines and CI run as root); without the right to
mount they are reported as skipped, never as passed."""

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from matview.core.io import MaterialError, read_image, write_image

REPO = Path(__file__).resolve().parents[2]
FORMATS = {".png": (8, 16), ".tif": (8, 16, "half", "float"), ".exr": ("half", "float"), ".jpg": (8,)}


def noise_image(size=256, channels=3, seed=0):
    """Incompressible pixels: a PNG of this is far larger than the full disk's free space."""
    return np.random.default_rng(seed).random((size, size, channels), dtype=np.float32)


def run_python(code: str, **kwargs) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1"}
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120, **kwargs)


def fill(folder: Path) -> None:
    """Fill the file system holding `folder` to the last byte."""
    with open(folder / "filler", "wb", buffering=0) as handle:
        for block in (4096, 1):
            try:
                while True:
                    handle.write(b"\0" * block)
            except OSError:
                pass


@pytest.fixture
def small_disk(tmp_path):
    """A 256 KiB tmpfs (unmounted afterwards); call `fill(path)` to make it full."""
    mount = tmp_path / "disk"
    mount.mkdir()
    if os.geteuid() != 0:
        pytest.skip("full-disk tests mount a tmpfs, which needs root")
    result = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=256k", "tmpfs", str(mount)], capture_output=True, text=True)
    if result.returncode:
        pytest.skip(f"cannot mount a tmpfs here: {result.stderr.strip()}")
    try:
        yield mount
    finally:
        subprocess.run(["umount", "-l", str(mount)], check=True)


def hidden(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.name.startswith("."))


# --- defects 1 and 3: a full disk -------------------------------------------------------------

@pytest.mark.parametrize("extension, bits", [(e, b) for e, depths in FORMATS.items() for b in depths if e != ".jpg"])
def test_full_disk_write_fails_naming_the_file_and_keeps_the_earlier_one(small_disk, extension, bits):
    path = small_disk / f"map{extension}"
    write_image(path, np.full((4, 4, 3), 0.5, np.float32), bits=bits)
    earlier = path.read_bytes()
    fill(small_disk)
    with pytest.raises(MaterialError, match=rf"{path}: writing failed"):
        write_image(path, noise_image(), bits=bits)
    assert path.read_bytes() == earlier
    assert hidden(small_disk) == []


def test_full_disk_jpeg_write_is_an_error_not_an_exit(small_disk):
    path = small_disk / "photo.jpg"
    write_image(path, np.full((4, 4, 3), 0.5, np.float32))
    earlier = path.read_bytes()
    fill(small_disk)
    result = run_python(
        "import numpy as np\nfrom matview.core.io import MaterialError, write_image\n"
        f"try:\n    write_image({str(path)!r}, np.random.default_rng(0).random((256, 256, 3), dtype=np.float32))\n"
        "except MaterialError as error:\n    print('MaterialError:', error)\n"
    )
    assert result.returncode == 0, result.stderr
    assert f"MaterialError: {path}: writing failed" in result.stdout
    assert path.read_bytes() == earlier
    assert hidden(small_disk) == []


def test_jpeg_round_trip_and_channels(tmp_path):
    image = noise_image(32, 3) * 0 + np.linspace(0, 1, 32, dtype=np.float32)[None, :, None]
    for channels, read_channels in ((1, 1), (2, 1), (3, 3), (4, 3)):
        path = tmp_path / f"c{channels}.jpg"
        write_image(path, np.repeat(image[:, :, :1], channels, axis=2))
        back = read_image(path)
        assert back.shape == (32, 32, read_channels)
        np.testing.assert_allclose(back[:, :, 0], image[:, :, 0], atol=0.02)


def test_render_cli_on_a_full_disk_fails_clearly(small_disk, capsys):
    from matview.cli import main

    fill(small_disk)
    out = small_disk / "r.png"
    code = main(["render", str(REPO / "matview/samples/material"), "--size", "256", "-o", str(out)])
    captured = capsys.readouterr()
    assert code == 1
    assert "wrote" not in captured.out
    assert f"{out}: writing failed" in captured.err
    assert not out.exists() and hidden(small_disk) == []


def test_export_on_a_full_disk_keeps_the_earlier_export(small_disk):
    import torch

    from matview.core.export import export_gltf

    generator = torch.Generator().manual_seed(0)
    small = torch.rand(10, 8, 8, generator=generator)
    export_gltf(small, small_disk / "m.gltf")
    before = {p.name: p.read_bytes() for p in small_disk.iterdir()}
    fill(small_disk)
    with pytest.raises(MaterialError, match="writing failed"):
        export_gltf(torch.rand(10, 256, 256, generator=generator), small_disk / "m.gltf")
    (small_disk / "filler").unlink()
    assert {p.name: p.read_bytes() for p in small_disk.iterdir()} == before


# --- defect 2: decompression bombs ---------------------------------------------------------

def png_bomb(path: Path, width: int, height: int) -> Path:
    """A valid 1-bit grey PNG of `width` x `height` black pixels: a decompression bomb, tiny on
    disk (20000²: 48 KB) and huge decoded (matview reads pixels as float32)."""
    import struct
    import zlib

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    compressor, rows = zlib.compressobj(9), b"\0" * ((1 + (width + 7) // 8) * 100)
    parts = [compressor.compress(rows) for _ in range(height // 100)]
    parts.append(compressor.compress(b"\0" * (1 + (width + 7) // 8) * (height % 100)) + compressor.flush())
    header = struct.pack(">IIBBBBB", width, height, 1, 0, 0, 0, 0)
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header) + chunk(b"IDAT", b"".join(parts)) + chunk(b"IEND", b""))
    return path


def test_a_declared_size_past_the_limit_is_refused_before_decoding(tmp_path):
    from matview.core.io import image_size, load_photo

    bomb = png_bomb(tmp_path / "bomb.png", 20000, 20000)
    assert bomb.stat().st_size < 100_000 and image_size(bomb) == (20000, 20000)  # the header alone is fine
    for read in (read_image, lambda path: load_photo(path, 64)):
        with pytest.raises(MaterialError, match=rf"{bomb}: declares 20000x20000 px, past the decoding limit of 268,435,456 px .*MATVIEW_MAX_IMAGE_PIXELS"):
            read(bomb)


def test_the_pixel_limit_is_configurable(tmp_path, monkeypatch):
    from matview.core.io import load_photo

    bomb = png_bomb(tmp_path / "bomb.png", 2000, 1000)
    assert bomb.stat().st_size < 20_000
    monkeypatch.setenv("MATVIEW_MAX_IMAGE_PIXELS", "1000000")
    with pytest.raises(MaterialError, match="declares 2000x1000 px"):
        load_photo(bomb, 64)
    monkeypatch.setenv("MATVIEW_MAX_IMAGE_PIXELS", "2000000")
    assert load_photo(bomb, 64).abs().max() == 0
    monkeypatch.setenv("MATVIEW_MAX_IMAGE_PIXELS", "lots")
    with pytest.raises(ValueError, match="MATVIEW_MAX_IMAGE_PIXELS='lots': expected a positive integer"):
        load_photo(bomb, 64)


def test_a_capture_of_a_bomb_fails_fast_in_little_memory(tmp_path):
    """A 48 KB PNG of 20000² took 11.6 GB (and minutes) before the limit."""
    bomb = png_bomb(tmp_path / "bomb.png", 20000, 20000)
    # the child's own peak (VmHWM of its memory map): getrusage's ru_maxrss keeps the high-water mark
    # of the process it was spawned from across exec, i.e. this pytest process's size (1.6 GB late in the suite)
    result = run_python(
        "import sys\nfrom matview.cli import main\n"
        f"code = main(['capture', {str(bomb)!r}, '--quiet', '--device', 'cpu', '-o', {str(tmp_path / 'out')!r}])\n"
        "peak_kb = next(int(line.split()[1]) for line in open('/proc/self/status') if line.startswith('VmHWM'))\n"
        "print('peak_mb', peak_kb // 1024)\nsys.exit(code)\n"
    )
    assert result.returncode == 1
    assert "declares 20000x20000 px" in result.stderr
    assert int(result.stdout.split("peak_mb")[1]) < 1500
    assert not (tmp_path / "out").exists()


# --- defect 6: undecodable OpenImageIO messages ----------------------------------------------

def test_a_corrupt_exr_header_names_the_file(tmp_path, capsys):
    from matview.cli import main

    good = tmp_path / "good.exr"
    write_image(good, np.full((8, 8, 3), 0.5, np.float32))
    data = bytearray(good.read_bytes())
    data[15] = 0xFF  # inside an attribute's type name: OpenImageIO's message is not UTF-8
    bad = tmp_path / "bad.exr"
    bad.write_bytes(bytes(data))
    with pytest.raises(MaterialError, match=rf"^{bad}: "):
        read_image(bad)
    assert main(["lpips", str(bad), str(good)]) == 1
    assert f"error: {bad}: " in capsys.readouterr().err


# --- defect 4: a capture folder is replaced as a whole ------------------------------------------

def fake_capture(seeds, value):
    """A CaptureResult of constant maps (no sampling): cheap to write again and again."""
    import torch

    from matview.capture import CaptureResult

    maps = torch.full((len(seeds), 10, 16, 16), value)
    maps[:, 7:9], maps[:, 9] = 0, 1
    errors = torch.arange(len(seeds), dtype=torch.float32)
    return CaptureResult(replicates=maps, seeds=list(seeds), render_errors=errors, ranks=torch.arange(1, len(seeds) + 1),
                         inputs=[], variant="colocated")


def snapshot(folder: Path) -> dict[str, bytes]:
    """Every visible file under `folder`, by relative path."""
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*"))
            if p.is_file() and not any(part.startswith(".") for part in p.relative_to(folder).parts)}


def test_kill_9_during_a_capture_over_an_earlier_one_leaves_it_wholly_old_or_wholly_new(tmp_path, one_torch_thread):
    """A child process writes capture B over A, A over B, … until it is killed at a random
    moment (within two rounds); every kill must leave one whole capture, A or B, and the
    user's own file in place."""
    import random
    import signal

    from matview.capture import write_capture

    captures = {"A": fake_capture([0, 1, 2], 0.25), "B": fake_capture([1, 3], 0.75)}
    expected = {}
    for name, result in captures.items():
        write_capture(result, tmp_path / f"reference-{name}")
        expected[name] = snapshot(tmp_path / f"reference-{name}")
    import time

    start = time.perf_counter()
    write_capture(captures["B"], tmp_path / "reference-A")
    write_capture(captures["A"], tmp_path / "reference-A")
    cycle = time.perf_counter() - start  # one B-then-A round on this machine
    out = tmp_path / "out"
    write_capture(captures["A"], out)
    (out / "notes.txt").write_text("mine")
    random.seed(12)
    outcomes = {"A": 0, "B": 0}
    interrupted = 0
    for _ in range(24):
        pid = os.fork()
        if pid == 0:  # the child: write captures in turn until killed
            try:
                while True:
                    for name in ("B", "A"):
                        write_capture(captures[name], out)
            finally:
                os._exit(1)
        time.sleep(random.uniform(0.005, 0.005 + 2 * cycle))
        os.kill(pid, signal.SIGKILL)
        os.waitpid(pid, 0)
        state = snapshot(out)
        assert state.pop("notes.txt") == b"mine"
        matches = [name for name, files in expected.items() if state == files]
        assert matches, f"a mixed capture: {sorted(state)}"
        outcomes[matches[0]] += 1
        interrupted += bool(hidden(tmp_path))
    # most kills land mid-write (temporaries left): each of those left the capture being replaced
    assert interrupted >= 12 and outcomes["B"] > 0, (outcomes, interrupted)
    write_capture(captures["B"], out)  # the next run clears what the killed ones left
    assert hidden(tmp_path) == [] and hidden(out) == []
    print(f"kill -9 outcomes: {outcomes}, temporaries left by {interrupted} of 24 kills")


def test_a_refusal_is_found_before_anything_is_written(tmp_path):
    from matview.capture import write_capture

    out = tmp_path / "out"
    write_capture(fake_capture([0, 1], 0.25), out)
    (out / "seed-0001" / "my-notes.txt").write_text("mine")
    before = snapshot(out)
    with pytest.raises(MaterialError, match=r"seed-0001: exists and holds files other than MatFusion maps \(my-notes.txt\)"):
        write_capture(fake_capture([0, 1], 0.75), out)
    assert snapshot(out) == before and hidden(tmp_path) == []


def test_an_earlier_seed_folder_holding_user_files_is_kept(tmp_path):
    from matview.capture import write_capture

    out = tmp_path / "out"
    write_capture(fake_capture([0, 1], 0.25), out)
    (out / "seed-0001" / "my-notes.txt").write_text("mine")
    write_capture(fake_capture([0, 5], 0.75), out)
    assert sorted(p.name for p in out.iterdir()) == ["ranking.json", "seed-0000", "seed-0001", "seed-0005"]
    assert (out / "seed-0001" / "my-notes.txt").read_text() == "mine"


def test_a_users_own_ranking_json_is_not_overwritten(tmp_path):
    from matview.capture import write_capture

    out = tmp_path / "out"
    out.mkdir()
    (out / "ranking.json").write_text('{"my": "league table"}')
    with pytest.raises(MaterialError, match=r"ranking.json: not a matview ranking .* refusing to overwrite it"):
        write_capture(fake_capture([0], 0.25), out)
    assert (out / "ranking.json").read_text() == '{"my": "league table"}'
    assert sorted(p.name for p in out.iterdir()) == ["ranking.json"]


# --- defect 5: session databases -------------------------------------------------------------

def session_with_a_pick(path: Path, photo: Path) -> None:
    from matview.sessions import SessionDB

    with SessionDB(path) as db:
        capture = db.add_capture(db.start_session("s"), inputs=[photo], variant="colocated", model_id="m", steps=4,
                                 camera_distance=2.4, replicates=[{"seed": 0, "render_error": 0.1, "rank": 1},
                                                                  {"seed": 1, "render_error": 0.2, "rank": 2}])
        db.record_pick(capture, 1)


@pytest.fixture
def photo_file(tmp_path):
    path = tmp_path / "photo.png"
    write_image(path, np.full((16, 16, 3), 0.5, np.float32))
    return path


def test_session_stats_opens_the_database_read_only(tmp_path, photo_file, capsys):
    from matview.cli import main

    path = tmp_path / "s.sqlite"
    session_with_a_pick(path, photo_file)
    before = path.read_bytes(), path.stat().st_mtime_ns
    assert main(["session", "stats", str(path), "--json"]) == 0
    assert '"count": 1' in capsys.readouterr().out
    assert (path.read_bytes(), path.stat().st_mtime_ns) == before


def test_a_foreign_sqlite_file_is_refused_untouched(tmp_path, capsys):
    import sqlite3

    from matview.cli import main
    from matview.sessions import SessionDB

    path = tmp_path / "accounts.sqlite"
    raw = sqlite3.connect(path)
    raw.execute("CREATE TABLE accounts (name TEXT, balance REAL)")
    raw.execute("INSERT INTO accounts VALUES ('ann', 12.5)")
    raw.commit()
    raw.close()
    before = path.read_bytes()
    with pytest.raises(ValueError, match=r"accounts.sqlite: not a usable matview session database: .*tables: accounts.*refusing to modify it"):
        SessionDB(path)
    assert main(["session", "stats", str(path)]) == 1
    assert "not a usable matview session database" in capsys.readouterr().err
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["accounts.sqlite"]


def test_a_session_database_on_a_read_only_disk(small_disk, photo_file, capsys):
    from matview.cli import main
    from matview.sessions import SessionDB

    path = small_disk / "s.sqlite"
    session_with_a_pick(path, photo_file)
    subprocess.run(["mount", "-o", "remount,ro", str(small_disk)], check=True)
    assert main(["session", "stats", str(path), "--json"]) == 0
    assert '"count": 1' in capsys.readouterr().out
    with pytest.raises(ValueError, match=r"s.sqlite: read-only"):
        SessionDB(path)
    with pytest.raises(ValueError, match=r"is a folder, not a session database file"):
        SessionDB(small_disk)


def test_a_pick_on_a_full_disk_is_a_clear_error_and_loses_nothing(small_disk, photo_file):
    from matview.sessions import SessionDB

    path = small_disk / "s.sqlite"
    session_with_a_pick(path, photo_file)
    with SessionDB(path) as db:
        capture = db.captures()[0].id
        fill(small_disk)
        with pytest.raises(ValueError, match=r"s.sqlite: the disk is full; nothing was recorded"):
            for _ in range(1000):
                db.record_pick(capture, 0)
        (small_disk / "filler").unlink()
        db.record_pick(capture, 0)
        assert [p.seed for p in db.picks()][:2] == [1, 0]


def test_opening_while_another_connection_creates_the_tables(tmp_path):
    """The deterministic form of the race below: "database is locked" at once, before."""
    import sqlite3
    import threading
    import time

    from matview.sessions import database as session

    path = tmp_path / "s.sqlite"
    creator = sqlite3.connect(path, isolation_level=None, check_same_thread=False)
    creator.execute("BEGIN IMMEDIATE")
    for statement in "".join(session.MIGRATIONS).split(";"):
        if statement.strip():
            creator.execute(statement)
    creator.execute(f"PRAGMA user_version = {session.SCHEMA_VERSION}")
    threading.Timer(0.3, creator.execute, ("COMMIT",)).start()
    start = time.perf_counter()
    with session.SessionDB(path) as db:
        assert db.start_session() == 1
    assert time.perf_counter() - start >= 0.25
    creator.close()


def test_concurrent_creation_of_one_session_database(tmp_path):
    """Several processes creating the same new database at once: all succeed (about 1 in 100
    failed with "database is locked" at PRAGMA journal_mode = WAL before)."""
    import multiprocessing

    context = multiprocessing.get_context("fork")
    failures = []
    for round_ in range(6):
        path = tmp_path / f"s{round_}.sqlite"
        barrier = context.Barrier(4)
        results = context.Queue()
        workers = [context.Process(target=create_and_start, args=(path, barrier, results, delay / 1000))
                   for delay in (0, 1, 2, 3)]
        for worker in workers:
            worker.start()
        outcomes = [results.get(timeout=60) for _ in workers]
        for worker in workers:
            worker.join()
        failures += [outcome for outcome in outcomes if outcome != "ok"]
        from matview.sessions import SessionDB

        with SessionDB(path, readonly=True) as db:
            assert len(db.sessions()) == 4
    assert failures == []


def create_and_start(path, barrier, results, delay):
    import time

    from matview.sessions import SessionDB

    try:
        barrier.wait()
        time.sleep(delay)  # staggered, so some open while another is creating the tables
        with SessionDB(path) as db:
            db.start_session()
        results.put("ok")
    except Exception as error:  # reported to the parent, which fails the test
        results.put(f"{type(error).__name__}: {error}")


# --- defect 7: hostile config.json ----------------------------------------------------------

HOSTILE_VALUES = [0, -1, 1, 3, 7, 100000, 10**30, 1e300, -1e-9, 0.5, float("nan"), float("inf"), True, False, None,
                  "x", "", [], [0], [-5], [1] * 50, {}, {"a": 1}]
ISSUE_CASES = [
    {"unet": {"attention_head_dim": 0, "attention_heads": None}},
    {"unet": {"norm_groups": 0}},
    {"unet": {"widths": [-16, 32, 64, 64]}},
    {"unet": {"blocks_down": 100000, "blocks_up": 100001}},
    {"schedule": {"name": "cosine"}},
    {"schedule": {"num_timesteps": 0}},
    {"schedule": {"beta_start": "x"}},
    {"schedule": {"sampler_compat": "k-diffusion"}},
    {"schedule": {"zero_snr": "no"}},
    {"schedule": {"warp": 2}},
    {"provenance": {"resolution": 36}},
    {"provenance": {"resolution": True}},
    {"provenance": {"run": {"data": {"resolution": 0}}}},
    {"unet": {"norm_eps": 0}},
    {"unet": {"timestep_scale": float("nan")}},
    {"unet": {"time_max_period": -1}},
    {"unet": {"norm_groups": 7}},
]


@pytest.fixture(scope="module")
def tiny_checkpoint(tmp_path_factory):
    import torch

    from matview.diffusion import models

    torch.manual_seed(0)
    return models.save(models.build("tiny", "colocated"), tmp_path_factory.mktemp("models") / "tiny",
                       provenance={"resolution": 32})


def hostile_configs(base: dict, count: int, seed: int = 0):
    """The issue's cases, then `count` random ones: a field of unet/schedule/provenance (or the
    whole file) replaced by a hostile value, or the text broken."""
    import copy
    import json
    import random

    rng = random.Random(seed)
    for case in ISSUE_CASES:
        config = copy.deepcopy(base)
        for section, fields in case.items():
            config[section].update(fields)
        yield json.dumps(config)
    yield "[" * 100000 + "]" * 100000
    yield json.dumps(base)[:-7]
    yield json.dumps({**base, "provenance": {"resolution": 32, "deep": json.loads("[" * 900 + "]" * 900)}})
    for _ in range(count):
        config = copy.deepcopy(base)
        section = rng.choice(["unet", "unet", "unet", "schedule", "top", "provenance"])
        value = rng.choice(HOSTILE_VALUES)
        if section == "top":
            key = rng.choice([*base, "extra"])
            config = value if rng.random() < 0.2 else {**config, key: value}
        elif section == "provenance":
            config["provenance"]["resolution"] = rng.choice([value, 64, 32])
        else:
            config[section][rng.choice([*base[section], "extra"])] = value
        yield json.dumps(config)


def test_fuzzed_config_json_is_refused_clearly_or_works(tiny_checkpoint, tmp_path):
    import json
    import time

    import torch

    from matview.diffusion import models
    from matview.capture import capture

    base = json.loads((tiny_checkpoint / "config.json").read_text())
    folder = tmp_path / "hostile"
    folder.mkdir()
    os.link(tiny_checkpoint / "model.safetensors", folder / "model.safetensors")
    photo = torch.rand(3, 32, 32)
    refused = worked = 0
    for text in hostile_configs(base, count=150):
        (folder / "config.json").write_text(text)
        start = time.perf_counter()
        try:
            model = models.load(folder)
        except models.CheckpointError as error:
            assert str(error).startswith((str(folder / "config.json"), str(folder / "model.safetensors"))), error
            refused += 1
        else:
            result = capture(photo, model=model, seeds=[0], steps=1, progress=False, device="cpu")
            assert torch.isfinite(result.replicates).all() and torch.isfinite(result.render_errors).all(), text
            worked += 1
        assert time.perf_counter() - start < 30, text[:200]   # a hang guard, not a speed target (shared CPUs)
    assert refused > 50 and worked > 10, (refused, worked)


# --- defect 8: command-line arguments are checked before any work ----------------------------

SAMPLE_MATERIAL = REPO / "matview/samples/material"
SAMPLE_PHOTO = REPO / "matview/samples/flash.png"


def bad_arguments(tmp_path):
    """(argv, the message expected): every one must fail at once with that message."""
    a_file = tmp_path / "a-file.txt"
    a_file.write_text("mine")
    capture = ["capture", str(SAMPLE_PHOTO), "--steps", "1"]
    render = ["render", str(SAMPLE_MATERIAL)]
    out = ["-o", str(tmp_path / "out")]
    return [
        (capture + ["--device", "bogus", *out], "--device: expected a torch device"),
        (capture + ["--device", "cuda:99", *out], "--device: cuda:99 is not available"),
        (capture + ["--resolution", "100000", *out], "--resolution: expected an integer in 1..4096"),
        (capture + ["--num-seeds", "1000000000", *out], "--num-seeds: expected an integer in 1..1000"),
        (capture + ["--seeds", "1,99999999999999999999", *out], "--seeds wants comma-separated"),
        (capture + ["--camera-distance", "inf", *out], "--camera-distance: expected a finite number"),
        (capture + ["--camera-distance", "1e300", *out], "--camera-distance: expected a finite number in"),
        (capture + ["--fov", "1e-300", *out], "--fov: expected a finite number in"),
        (capture + ["--guidance-scale", "nan", *out], "--guidance-scale: expected a finite number"),
        (capture + ["--guidance-scale", "inf", *out], "--guidance-scale: expected a finite number"),
        (capture + ["--photo-guidance", "inf", *out], "--photo-guidance: expected a finite number"),
        (capture + ["-o", str(a_file)], "a-file.txt: exists and is not a folder"),
        (capture + ["-o", str(a_file / "out")], "a-file.txt is a file, not a folder"),
        (render + ["--size", "100000", "-o", str(tmp_path / "r.png")], "--size: expected an integer in 1..8192"),
        (render + ["--camera-distance", "1e300", "-o", str(tmp_path / "r.png")], "--camera-distance: expected a finite number in"),
        (render + ["--light=1e39,0,1", "-o", str(tmp_path / "r.png")], "coordinates within ±10000"),
        (render + ["--device", "bogus", "-o", str(tmp_path / "r.png")], "--device: expected a torch device"),
        (render + ["-o", str(a_file / "r.png")], "a-file.txt is a file, not a folder"),
        (render + ["-o", str(tmp_path)], "is a folder; name an image file"),
        (["lpips", str(SAMPLE_PHOTO), str(SAMPLE_PHOTO), "--device", "bogus"], "--device: expected a torch device"),
        (["eval", str(SAMPLE_MATERIAL), "--variant", "colocated", "--num-seeds", "0", "-o", str(tmp_path / "r.json")],
         "--num-seeds: expected an integer in 1..1000"),
        (["eval", str(SAMPLE_MATERIAL), "--variant", "colocated", "--camera-distance", "nan", "-o", str(tmp_path / "r.json")],
         "--camera-distance: expected a finite number"),
        (["eval", str(SAMPLE_MATERIAL), "--variant", "colocated", "-o", str(a_file / "r.json")], "a-file.txt is a file"),
    ]


def test_bad_cli_arguments_fail_at_once_with_one_clear_error(tmp_path, capsys):
    import time

    from matview.cli import main

    for argv, message in bad_arguments(tmp_path):
        start = time.perf_counter()
        try:
            code = main(argv)
        except SystemExit as exit:
            code = exit.code
        err = capsys.readouterr().err
        assert code in (1, 2), argv
        assert message in err and "Traceback" not in err, (argv, err)
        assert time.perf_counter() - start < 3, argv  # before any model is loaded or sample drawn
        assert not (tmp_path / "out").exists() and not (tmp_path / "r.png").exists()


def test_plain_cuda_is_accepted_only_where_there_is_a_gpu():
    import argparse

    import torch

    from matview.cli.arguments import device

    if torch.cuda.is_available():
        assert device("cuda") == "cuda"
    else:
        with pytest.raises(argparse.ArgumentTypeError, match="cuda is not available on this machine"):
            device("cuda")
    assert device("cpu") == "cpu"


def test_an_unwritable_output_is_found_before_sampling(small_disk, capsys):
    from matview.cli import main

    subprocess.run(["mount", "-o", "remount,ro", str(small_disk)], check=True)
    for argv in (["capture", str(SAMPLE_PHOTO), "-o", str(small_disk / "out")],
                 ["render", str(SAMPLE_MATERIAL), "-o", str(small_disk / "r.png")]):
        try:
            code = main(argv)
        except SystemExit as exit:
            code = exit.code
        assert code in (1, 2)
        assert f"cannot write in {small_disk} (read-only or no permission)" in capsys.readouterr().err


def test_capture_checks_its_output_before_sampling(tmp_path):
    import torch

    from matview.capture import capture

    a_file = tmp_path / "a-file.txt"
    a_file.write_text("mine")
    steps = []
    with pytest.raises(MaterialError, match="exists and is not a folder"):
        capture(torch.rand(3, 32, 32), seeds=[0], steps=1, out=a_file, callback=steps.append, progress=False, device="cpu")
    assert steps == [] and a_file.read_text() == "mine"


@pytest.mark.parametrize("format", ["png", "png16", "tiff", "exr"])
def test_a_capture_on_a_full_disk_keeps_the_earlier_one(small_disk, format):
    from matview.capture import write_capture

    out = small_disk / "out"
    write_capture(fake_capture([0, 1], 0.25), out, format=format)
    before = snapshot(out)
    fill(small_disk)
    noisy = fake_capture([0, 1, 2], 0.75)
    noisy.replicates = noisy.replicates.new_tensor(np.random.default_rng(0).random((3, 10, 64, 64), dtype=np.float32))
    with pytest.raises(MaterialError, match="writing failed"):
        write_capture(noisy, out, format=format)
    assert snapshot(out) == before
    assert hidden(small_disk) == [] and hidden(out) == []

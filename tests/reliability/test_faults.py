"""Fault tests, second pass (issue 27): hostile names through capture-batch and export, mounts and
the working folder under a capture's output, exports over a user's files, unreadable photos in a
batch, and the smaller ones (session databases and image writes on a full disk, list files that are
not lists, integers of thousands of digits). Each test reproduces a defect the fault probe found; see
docs/reliability.md.

The mount tests mount a small tmpfs (the machines and CI run as root); without the right to mount
they are reported as skipped, and the same refusal is also tested with a faked device id."""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

import numpy as np
import pytest
import torch

from matview.capture.batch import RECORDS, SUMMARY, capture_batch, capture_names, find_photos, read_records
from matview.cli import main
from matview.core.io import MaterialError, write_image
from matview.diffusion import models
from matview.render import render_colocated
from tests.reliability.test_reliability import fill
from tests.synthetic_materials import smooth_material

SETTINGS = dict(variant="colocated", num_seeds=1, steps=2, resolution=32, device="cpu")


@pytest.fixture(scope="module")
def model(tmp_path_factory):
    return str(models.save(models.build("tiny", "colocated"), tmp_path_factory.mktemp("model") / "model"))


def photo(path: Path, index: int = 0) -> Path:
    image = render_colocated(smooth_material(index, 32), 2.414).clamp(0, 1)
    write_image(path, image.pow(1 / 2.2).permute(1, 2, 0))
    return path


def tree(folder: Path) -> list[str]:
    """Every path under `folder`, relative, sorted."""
    return sorted(str(p.relative_to(folder)) for p in folder.rglob("*"))


# --- defect 1: a photo's file name lets capture-batch write outside OUT -----------------------------

HOSTILE_PHOTOS = ["...png", "..png", ".records.png", "summary.tsv.png", "SUMMARY.TSV.png", ".hidden.png"]


def test_hostile_photo_names_get_safe_capture_names(tmp_path):
    paths = [photo(tmp_path / name, index) for index, name in enumerate(["a.png", *HOSTILE_PHOTOS])]
    names = capture_names(paths)
    assert names[paths[0]] == "a"
    for path in paths[1:]:
        name = names[path]
        assert name not in ("", ".", "..") and "/" not in name and not name.startswith("."), (path.name, name)
        assert name.casefold() not in (RECORDS, SUMMARY), (path.name, name)
    assert len(set(names.values())) == len(paths)
    assert capture_names(paths) == names                            # the same list, the same folders


@pytest.mark.usefixtures("one_torch_thread")
def test_capture_batch_never_writes_outside_out_whatever_the_photo_names(tmp_path, model):
    source = tmp_path / "photos"
    for index, name in enumerate(["a.png", *HOSTILE_PHOTOS, "z.png"]):
        photo(source / name, index)
    parent = tmp_path / "parent"
    parent.mkdir()
    (parent / "mine.txt").write_text("mine")
    inode = parent.stat().st_ino
    out = parent / "OUT"
    photos = find_photos(source)
    done = capture_batch(photos, out, progress=False, model=model, **SETTINGS)
    assert len(done) == len(photos) == 8
    assert sorted(p.name for p in parent.iterdir()) == ["OUT", "mine.txt"] and parent.stat().st_ino == inode
    assert (parent / "mine.txt").read_text() == "mine"
    names = capture_names(photos)
    assert sorted(p.name for p in out.iterdir()) == sorted([RECORDS, SUMMARY, *names.values()])
    for name in names.values():
        assert (out / name / "ranking.json").is_file() and (out / name / "seed-0000" / "diffuse.png").is_file()
    rows = (out / SUMMARY).read_text().splitlines()
    assert len(rows) == 1 + 8
    again = capture_batch(photos, out, progress=False, model=model, **SETTINGS)    # a rerun: all complete
    assert again == [] and len(read_records(out)) == 8


def test_records_that_are_not_matview_records_are_skipped(tmp_path):
    """A stray JSON list in .records (what a capture named .records left) broke every later run."""
    out = tmp_path / "out"
    (out / RECORDS).mkdir(parents=True)
    (out / RECORDS / "ranking.json").write_text("[1, 2]")
    (out / RECORDS / "x.json").write_text('{"name": "../x"}')
    assert read_records(out) == []


# --- defect 2: replacing a capture folder must not empty a disk mounted inside it -----------------

def fake_capture(seeds, value):
    """A CaptureResult of constant maps (no sampling)."""
    from matview.capture import CaptureResult

    maps = torch.full((len(seeds), 10, 16, 16), value)
    maps[:, 7:9], maps[:, 9] = 0, 1
    return CaptureResult(replicates=maps, seeds=list(seeds), render_errors=torch.arange(len(seeds), dtype=torch.float32),
                         ranks=torch.arange(1, len(seeds) + 1), inputs=[], variant="colocated")


@pytest.fixture
def mounted(tmp_path):
    """mount(folder): a small tmpfs mounted at `folder` (unmounted afterwards)."""
    mounts = []

    def mount(folder: Path) -> Path:
        folder.mkdir(parents=True, exist_ok=True)
        if os.geteuid() != 0:
            pytest.skip("the mount tests mount a tmpfs, which needs root (the st_dev test covers the logic)")
        result = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=256k", "tmpfs", str(folder)], capture_output=True,
                                text=True)
        if result.returncode:
            pytest.skip(f"cannot mount a tmpfs here: {result.stderr.strip()}")
        mounts.append(folder)
        return folder

    yield mount
    if mounts:  # wherever a defect moved them: every mount under this test's folder is ours
        from matview.core.io import mount_points_under

        for point in reversed(mount_points_under(tmp_path)):
            subprocess.run(["umount", "-l", str(point)], check=True)


def hidden(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.name.startswith("."))


def test_a_capture_over_a_folder_with_a_disk_mounted_inside_is_refused(tmp_path, mounted):
    from matview.capture import write_capture

    out = tmp_path / "OUT"
    write_capture(fake_capture([0], 0.25), out)
    usb = mounted(out / "usb")
    (usb / "holiday.jpg").write_bytes(b"only copy")
    before = tree(out)
    with pytest.raises(MaterialError, match=rf"{out}: holds the mount point {usb}"):
        write_capture(fake_capture([0], 0.75), out)
    assert (usb / "holiday.jpg").read_bytes() == b"only copy" and os.path.ismount(usb)
    assert tree(out) == before and hidden(tmp_path) == []


def test_a_mount_inside_a_stale_temporary_is_never_deleted(tmp_path, mounted):
    """What the earlier defect left: a mount stranded in a dead process's `.OUT.old-*`."""
    from matview.capture import write_capture
    from matview.core.io import remove_stale_temporaries

    out = tmp_path / "OUT"
    write_capture(fake_capture([0], 0.25), out)
    stale = tmp_path / ".OUT.old-999999999-x"
    usb = mounted(stale / "usb")
    (usb / "holiday.jpg").write_bytes(b"only copy")
    assert stale not in remove_stale_temporaries(out)
    assert (usb / "holiday.jpg").read_bytes() == b"only copy"


def test_another_device_under_out_is_found_by_its_device_id(tmp_path, monkeypatch):
    """The same refusal without mounting: a folder whose st_dev differs from OUT's."""
    from matview.capture import write_capture
    from matview.core import io

    out = tmp_path / "OUT"
    write_capture(fake_capture([0], 0.25), out)
    (out / "usb").mkdir()
    (out / "usb" / "holiday.jpg").write_bytes(b"only copy")
    real = io._device

    monkeypatch.setattr(io, "_device", lambda path: real(path) + (1 if Path(path).name == "usb" else 0))
    with pytest.raises(MaterialError, match=rf"{out}: holds the mount point {out / 'usb'}"):
        write_capture(fake_capture([0], 0.75), out)
    assert (out / "usb" / "holiday.jpg").read_bytes() == b"only copy"
    assert io.remove_tree(out) == [out / "usb"] and (out / "usb" / "holiday.jpg").is_file()


def test_mount_points_are_read_from_mountinfo(tmp_path, monkeypatch):
    """A bind mount keeps the device id; /proc/self/mountinfo still lists it (escaped names too)."""
    from matview.core import io

    (tmp_path / "OUT" / "my disk").mkdir(parents=True)
    info = tmp_path / "mountinfo"
    info.write_text(f"22 28 0:21 / /proc rw - proc proc rw\n"
                    f"90 28 8:1 /data {str(tmp_path / 'OUT' / 'my disk').replace(' ', chr(92) + '040')} rw - ext4 /dev/sda1 rw\n")
    monkeypatch.setattr(io, "MOUNTINFO", info)
    assert io.mount_points_under(tmp_path / "OUT") == [tmp_path / "OUT" / "my disk"]
    assert io.mount_points_under(tmp_path / "OUT" / "my") == []


def test_a_capture_over_the_working_folder_or_an_ancestor_is_refused(tmp_path, monkeypatch):
    from matview.capture import write_capture

    out = tmp_path / "OUT"
    write_capture(fake_capture([0], 0.25), out)
    (out / "sub").mkdir()
    for working in (out, out / "sub"):
        monkeypatch.chdir(working)
        with pytest.raises(MaterialError, match=rf"{out}: is the working folder or holds it"):
            write_capture(fake_capture([0], 0.75), out)
        with pytest.raises(MaterialError, match="is the working folder or holds it"):
            write_capture(fake_capture([0], 0.75), ".")
        assert Path.cwd() == working.resolve() and os.path.samefile(os.getcwd(), working)
    monkeypatch.chdir(tmp_path)
    write_capture(fake_capture([0], 0.75), out)                     # from elsewhere: replaced


def test_an_empty_output_path_is_refused_before_any_work(tmp_path, capsys):
    photo(tmp_path / "p.png")
    for command in (["capture", str(tmp_path / "p.png")], ["capture-batch", str(tmp_path)],
                    ["render", str(tmp_path)], ["export", str(tmp_path), "--preset", "gltf"],
                    ["import-weights", str(tmp_path)], ["session", "fit-ranker", str(tmp_path / "db")], ["bench"]):
        with pytest.raises(SystemExit) as exit:
            main([*command, "-o", ""])
        assert exit.value.code == 2 and "empty path" in capsys.readouterr().err


# --- defect 3: export --name must not escape -o --------------------------------------------------

def small_material(folder: Path) -> Path:
    from matview.core.materials import save_material

    save_material(fake_capture([0], 0.4).replicates[0], folder)
    return folder


@pytest.mark.parametrize("name", ["../../escaped", "{tmp}/elsewhere/escaped", "a/b", "..", ".", "", ".hidden", "x" * 300])
def test_export_refuses_a_name_that_is_not_a_plain_file_name(tmp_path, capsys, name):
    name = name.format(tmp=tmp_path)                                # an absolute name, inside this test's folder
    (tmp_path / "elsewhere").mkdir()
    material = small_material(tmp_path / "in" / "seed-0000")
    out = tmp_path / "deep" / "er" / "out"
    before = tree(tmp_path)
    with pytest.raises(SystemExit) as exit:
        main(["export", str(material), "--preset", "gltf", "--name", name, "-o", str(out)])
    assert exit.value.code == 2 and f"--name {name!r}: expected a plain file name" in capsys.readouterr().err
    assert tree(tmp_path) == before


@pytest.mark.parametrize("name", ["../escaped", "{tmp}/escaped", "..", ".x"])
def test_the_export_functions_refuse_such_names_too(tmp_path, name):
    name = name.format(tmp=tmp_path)
    from matview.core.export import export_material
    from matview.core.export_presets import export_preset

    svbrdf = fake_capture([0], 0.4).replicates[0]
    for write in (lambda: export_preset(svbrdf, tmp_path / "out", name, "blender"),
                  lambda: export_material(svbrdf, tmp_path / "out", name)):
        with pytest.raises(ValueError, match=rf"name {name!r}: expected a plain file name"):
            write()
    assert tree(tmp_path) == []


# --- defect 4: export over a user's files ----------------------------------------------------------

def test_export_into_a_folder_of_other_files_is_refused_untouched(tmp_path, capsys):
    material = small_material(tmp_path / "in" / "seed-0000")
    out = tmp_path / "textures"
    out.mkdir()
    (out / "seed-0000_baseColor.png").write_bytes(b"the user's own")
    (out / "notes.txt").write_text("mine")
    assert main(["export", str(material), "--preset", "gltf", "-o", str(out)]) == 1
    error = capsys.readouterr().err
    assert f"{out}: holds files that are not an earlier matview export (notes.txt, seed-0000_baseColor.png)" in error
    assert (out / "seed-0000_baseColor.png").read_bytes() == b"the user's own" and tree(out) == [
        "notes.txt", "seed-0000_baseColor.png"]


def test_an_export_over_an_earlier_one_replaces_it_whole(tmp_path):
    from matview.core.export_presets import MANIFEST, export_preset
    from matview.core.materials import load_material

    svbrdf = fake_capture([0], 0.4).replicates[0]
    out = tmp_path / "oak"
    export_preset(svbrdf, out, "oak", "blender")
    inode = out.stat().st_ino
    paths = export_preset(svbrdf, out, "oak", "unreal")
    listed = json.loads((out / MANIFEST).read_text())["files"]
    assert sorted(p.name for p in out.iterdir()) == sorted([MANIFEST, *listed.values()])   # no blender files left
    assert all(path.parent == out and path.is_file() for path in paths.values())
    assert out.stat().st_ino != inode and hidden(tmp_path) == [] and load_material(out).tensor.shape == svbrdf.shape
    (out / "oak.blend").write_text("my scene")                      # a file of the user's beside an export
    with pytest.raises(MaterialError, match=r"not an earlier matview export \(oak.blend\)"):
        export_preset(svbrdf, out, "oak", "gltf")
    assert (out / "oak.blend").read_text() == "my scene"


# --- defect 6: one unreadable photo stopped the whole batch; other settings were taken as complete ----

@pytest.mark.usefixtures("one_torch_thread")
def test_an_unreadable_photo_is_recorded_and_the_batch_goes_on(tmp_path, model, capsys):
    source = tmp_path / "photos"
    photo(source / "a.png", 0)
    (source / "b.png").write_bytes(b"")                                     # 0 bytes
    (source / "c.jpg").write_text("not a photo at all")                     # text named .jpg
    photo(source / "d.png", 1)
    out = tmp_path / "out"
    command = ["capture-batch", str(source), "-o", str(out), "--model", model, "--num-seeds", "1", "--steps", "2",
               "--resolution", "32", "--device", "cpu", "--quiet"]
    for _ in range(2):                                                      # a rerun stops at the same place no more
        assert main(command) == 1
        error = capsys.readouterr().err
        assert f"2 of 4 photo(s) failed" in error and f"{source / 'b.png'}" in error and f"{source / 'c.jpg'}" in error
        assert [r["name"] for r in read_records(out)] == ["a", "d"]
        rows = [row.split("\t") for row in (out / SUMMARY).read_text().splitlines()]
        assert rows[0][-1] == "error" and [row[0] for row in rows[1:]] == ["a", "b", "c", "d"]
        failed = {row[0]: row[-1] for row in rows[1:]}
        assert failed["a"] == failed["d"] == "" and str(source / "b.png") in failed["b"] and "c.jpg" in failed["c"]
    photo(source / "b.png", 2)                                              # fixed: the next run captures it
    (source / "c.jpg").unlink()
    assert main(command) == 0
    assert [r["name"] for r in read_records(out)] == ["a", "b", "d"]
    assert [row.split("\t")[0] for row in (out / SUMMARY).read_text().splitlines()[1:]] == ["a", "b", "d"]


@pytest.mark.usefixtures("one_torch_thread")
def test_a_rerun_with_other_settings_captures_again(tmp_path, model):
    source = tmp_path / "photos"
    photo(source / "a.png", 0)
    photo(source / "b.png", 1)
    out, settings = tmp_path / "out", {**SETTINGS, "model": model}
    assert len(capture_batch(find_photos(source), out, progress=False, **settings)) == 2
    assert capture_batch(find_photos(source), out, progress=False, **settings) == []          # the same: complete
    seen = []
    redone = capture_batch(find_photos(source), out, progress=False, on_photo=lambda *event: seen.append(event),
                           **{**settings, "seeds": [3, 5]})
    assert [r["seeds"] for r in redone] == [[3, 5], [3, 5]]
    assert {name for name, what in seen if what == "other settings than its capture (seeds): capturing again"} == {"a", "b"}
    assert sorted(p.name for p in (out / "a").iterdir()) == ["ranking.json", "seed-0003", "seed-0005"]
    assert len(capture_batch(find_photos(source), out, progress=False, **{**settings, "seeds": [3, 5],
                                                                          "resolution": 64})) == 2
    assert capture_batch(find_photos(source), out, progress=False, **{**settings, "seeds": [3, 5], "resolution": 64,
                                                                       "device": "cpu", "batch_size": 1}) == []


def test_a_photo_listed_twice_through_a_link_is_refused(tmp_path):
    source = tmp_path / "photos"
    photo(source / "p.png")
    (source / "alias.png").symlink_to("p.png")
    with pytest.raises(MaterialError, match=r"is listed more than once \(the same file as .*\)"):
        find_photos(source)
    (source / "alias.png").unlink()
    os.link(source / "p.png", source / "hard.png")
    with pytest.raises(MaterialError, match="is listed more than once"):
        find_photos(source)
    (source / "hard.png").unlink()
    (tmp_path / "via").symlink_to(source)
    listing = tmp_path / "list.txt"
    listing.write_text("photos/p.png\nvia/p.png\n")
    with pytest.raises(MaterialError, match="p.png is listed more than once"):
        find_photos(listing)


# --- defect 8: hand-made session databases gave tracebacks; extreme features a ranker of NaN -----------

def session_with_features(path: Path, photo_path: Path) -> None:
    from matview.sessions import SessionDB

    with SessionDB(path) as db:
        replicates = [{"seed": seed, "render_error": 0.1 * (seed + 1), "rank": seed + 1,
                       "features": {"render_error": 0.1 * (seed + 1), "consensus": 0.3 - 0.1 * seed}} for seed in range(3)]
        for _ in range(2):
            capture = db.add_capture(db.start_session("s"), inputs=[photo_path], variant="colocated", model_id="m",
                                     steps=4, camera_distance=2.4, replicates=replicates)
            db.record_pick(capture, 1)


HOSTILE_DATABASES = {
    "null feature": ("UPDATE replicates SET features = '{\"render_error\": null, \"consensus\": 0.1}' WHERE seed = 1 "
                     "AND capture_id = 1", r"table replicates, row \d+ \(capture 1, seed 1\): feature 'render_error' is None"),
    "huge integer": ("UPDATE replicates SET features = '{\"render_error\": 1" + "0" * 400 + ", \"consensus\": 0.1}' "
                     "WHERE seed = 2 AND capture_id = 2", r"table replicates, row \d+ \(capture 2, seed 2\): feature "
                     r"'render_error' is 1000"),
    "extreme float": ("UPDATE replicates SET features = json_set(features, '$.consensus', -1e308) WHERE seed = 0",
                      r"table replicates, row \d+ \(capture 1, seed 0\): feature 'consensus' is -1e\+308"),
    "not an object": ("UPDATE replicates SET features = '[1, 2]' WHERE seed = 0 AND capture_id = 2",
                      r"table replicates, row \d+ \(capture 2, seed 0\): features are \[1, 2\]"),
    "picks without capture_id": ("DROP INDEX picks_by_capture; CREATE TABLE p2 (id INTEGER PRIMARY KEY, seed INTEGER, "
                                 "picked_at TEXT); INSERT INTO p2 SELECT id, seed, picked_at FROM picks; DROP TABLE picks; "
                                 "ALTER TABLE p2 RENAME TO picks",
                                 r"table picks has no column capture_id"),
}


@pytest.mark.parametrize("case", sorted(HOSTILE_DATABASES))
def test_a_hostile_session_database_is_refused_with_its_table_and_row(tmp_path, capsys, case):
    import sqlite3

    statements, message = HOSTILE_DATABASES[case]
    db = tmp_path / "s.sqlite"
    session_with_features(db, photo(tmp_path / "p.png"))
    with sqlite3.connect(db) as connection:
        connection.executescript("PRAGMA foreign_keys = OFF; " + statements)
    connection.close()
    before = db.read_bytes()
    ranker = tmp_path / "ranker.json"
    for command in (["session", "stats", str(db)], ["session", "stats", "--json", str(db)],
                    ["session", "fit-ranker", str(db), "-o", str(ranker)]):
        assert main(command) == 1, command
        error = capsys.readouterr().err
        assert error.startswith(f"matview session: error: {db}: ") and len(error.splitlines()) == 1, error
        assert __import__("re").search(message, error), error
    assert not ranker.exists() and db.read_bytes() == before


def test_a_ranker_fit_that_is_not_finite_is_not_written(tmp_path):
    from matview.capture.selection import PairwiseRanker

    groups = [({"a": [1e308, -1e308, 0.0]}, 0), ({"a": [-1e308, 1e308, 1.0]}, 1)]
    with pytest.raises(ValueError, match="not finite"):
        PairwiseRanker.fit(groups, features=["a"])


# --- defect 9: import-weights shares capture's config checks ------------------------------------------

TINY_OFFICIAL = Path(__file__).resolve().parents[2].parent / "shared" / "fixtures" / "unet_tiny"


def official_copy(tmp_path: Path, **changes) -> Path:
    import shutil

    source = tmp_path / "official"
    shutil.copytree(TINY_OFFICIAL, source)
    config = json.loads((source / "config.json").read_text())
    config.update(changes)
    (source / "config.json").write_text(json.dumps(config))
    return source


def test_a_deeply_nested_config_is_refused_by_import_weights(tmp_path, capsys):
    source = official_copy(tmp_path)
    (source / "config.json").write_text("[" * 100_000 + "]" * 100_000)
    assert main(["import-weights", str(source), "-o", str(tmp_path / "out")]) == 1
    error = capsys.readouterr().err
    assert f"{source / 'config.json'}: not a checkpoint config (JSON nested too deeply)" in error
    assert len(error.splitlines()) == 1 and not (tmp_path / "out").exists()


@pytest.mark.parametrize("key, value", [("wrong_heads", "false"), ("wrong_heads", 0), ("add_attention", "true"),
                                        ("convnext_time_embedding_activation", 1), ("in_channels", "16"),
                                        ("layers_per_block", "2"), ("block_out_channels", "abcd"),
                                        ("down_block_types", [["ConvnextDownBlock2D"]] * 4), ("norm_eps", "1e-5"),
                                        ("block_out_channels", 5)])
def test_config_values_of_the_wrong_type_are_refused_not_coerced(tmp_path, capsys, key, value):
    source = official_copy(tmp_path, **{key: value})
    assert main(["import-weights", str(source), "-o", str(tmp_path / "out")]) == 1
    error = capsys.readouterr().err
    assert error.startswith(f"matview import-weights: error: {source / 'config.json'}: ") and len(error.splitlines()) == 1
    assert not (tmp_path / "out").exists()


# --- defect 7: the pixel limit did not bound the memory of render, export and material loading ----------

def forbid_decoding(monkeypatch) -> None:
    """Make decoding a material's pixels fail the test (a refusal must come before it)."""
    from matview.core import materials

    def decoded(path):
        raise AssertionError(f"{path} was decoded")

    monkeypatch.setattr(materials, "read_image_and_depth", decoded)


def test_a_strip_past_the_memory_budget_is_refused_before_decoding(tmp_path, monkeypatch, capsys):
    strip = tmp_path / "strip.png"
    write_image(strip, np.full((64, 256, 3), 0.5, np.float32))             # 4:1, a strip of four 64² panels
    estimate = 4 * 64 * 256 * 3 * 4 + 64 * 64 * 10 * 4                     # 4x its float pixels + the SVBRDF
    monkeypatch.setenv("MATVIEW_MAX_DECODE_MEMORY", str(estimate))
    assert main(["render", str(strip), "--size", "16", "-o", str(tmp_path / "r.png")]) == 0   # within: rendered
    monkeypatch.setenv("MATVIEW_MAX_DECODE_MEMORY", str(estimate - 1))
    forbid_decoding(monkeypatch)
    assert main(["render", str(strip), "--size", "16", "-o", str(tmp_path / "r2.png")]) == 1
    error = capsys.readouterr().err
    assert f"{strip}: loading this material takes about" in error and "MATVIEW_MAX_DECODE_MEMORY" in error
    assert "strip.png 256x64x3" in error and not (tmp_path / "r2.png").exists()
    assert main(["export", str(strip), "--preset", "gltf", "-o", str(tmp_path / "e")]) == 1
    assert "past the budget" in capsys.readouterr().err and not (tmp_path / "e").exists()


def test_a_map_folder_past_the_memory_budget_is_refused_before_decoding(tmp_path, monkeypatch):
    from matview.core.materials import load_material, save_material

    save_material(fake_capture([0], 0.4).replicates[0], tmp_path / "m")      # four 16² maps
    monkeypatch.setenv("MATVIEW_MAX_DECODE_MEMORY", "10000")
    forbid_decoding(monkeypatch)
    with pytest.raises(MaterialError, match=rf"{tmp_path / 'm'}: loading this material takes about .* past the budget"):
        load_material(tmp_path / "m", 8)
    monkeypatch.setenv("MATVIEW_MAX_DECODE_MEMORY", "nonsense")
    with pytest.raises(ValueError, match="MATVIEW_MAX_DECODE_MEMORY='nonsense': expected a positive integer"):
        load_material(tmp_path / "m")


def test_the_default_budget_is_half_the_available_memory_at_most_8_gib(monkeypatch):
    from matview.core.io import decode_budget

    monkeypatch.delenv("MATVIEW_MAX_DECODE_MEMORY", raising=False)
    available = os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    assert decode_budget() == min(8 << 30, available // 2)


# --- defect 10, the smaller ones ------------------------------------------------------------------------

@pytest.mark.parametrize("name", ["../outside.png", "{tmp}/outside.png", "sub/base.png"])
def test_a_manifest_pointing_outside_its_folder_is_refused(tmp_path, name):
    from matview.core.export_presets import MANIFEST, export_preset
    from matview.core.materials import load_material

    svbrdf = fake_capture([0], 0.4).replicates[0]
    export_preset(svbrdf, tmp_path / "oak", "oak", "blender")
    (tmp_path / "outside.png").write_bytes((tmp_path / "oak" / "oak_BaseColor.png").read_bytes())
    manifest = json.loads((tmp_path / "oak" / MANIFEST).read_text())
    manifest["files"]["base"] = name.format(tmp=tmp_path)
    (tmp_path / "oak" / MANIFEST).write_text(json.dumps(manifest))
    with pytest.raises(MaterialError, match=r"the base file .* is not a file name in the manifest's folder"):
        load_material(tmp_path / "oak")


def test_a_killed_single_file_write_leaves_no_temporary_for_ever(tmp_path):
    target = tmp_path / "r.exr"
    write_image(target, np.full((4, 4, 3), 0.5, np.float32))
    stale = tmp_path / ".r.exr.tmp-999999999-abcdefgh.exr"                 # a dead process's
    stale.write_bytes(b"half")
    alive = tmp_path / f".r.exr.tmp-{os.getppid()}-abcdefgh.exr"          # a running one's: kept
    alive.write_bytes(b"busy")
    write_image(target, np.full((4, 4, 3), 0.25, np.float32))
    assert not stale.exists() and alive.exists()


def test_a_valid_session_database_on_a_full_disk_is_read_and_not_called_unusable(tmp_path, mounted, capsys):
    from matview.sessions import SessionDB, SessionError

    disk = mounted(tmp_path / "disk")
    path = disk / "s.sqlite"
    session_with_features(path, photo(tmp_path / "p.png"))
    before = path.read_bytes()
    fill(disk)
    with pytest.raises(SessionError) as raised:                   # SQLite has no room for its s.sqlite-shm
        SessionDB(path)
    assert str(raised.value).startswith(f"{path}: the disk is full; nothing was recorded") and "usable" not in str(raised.value)
    assert sorted(os.listdir(disk)) == ["filler", "s.sqlite"]     # no -shm or -wal left behind
    assert main(["session", "stats", "--json", str(path)]) == 0   # reading needs no room
    assert json.loads(capsys.readouterr().out)["overall"]["count"] == 2
    assert sorted(os.listdir(disk)) == ["filler", "s.sqlite"] and path.read_bytes() == before
    (disk / "filler").unlink()
    with SessionDB(path) as db:                                   # and it is usable once there is room
        db.record_pick(db.captures()[0].id, 0)


def test_a_new_session_database_on_a_full_disk_leaves_no_empty_file(tmp_path, mounted):
    from matview.sessions import SessionDB, SessionError

    disk = mounted(tmp_path / "disk")
    fill(disk)
    path = disk / "new.sqlite"
    with pytest.raises(SessionError, match=rf"{path}: the disk is full; nothing was recorded"):
        SessionDB(path)
    assert sorted(os.listdir(disk)) == ["filler"]


@pytest.mark.parametrize("content, message", [
    (b"photo.png\n\xff\xfe\x00binary\n", r"{list}: not a text list of photo paths \(line 2 is not UTF-8 text\)"),
    (b"ok.png\n" + b"a" * 5000 + b".png\n", r"{list}: line 2 is 5004 bytes long; expected a photo path of at most 4096"),
    (b"ok.png\n" + b"b" * 300 + b".png\n", r"{list}: line 2: not a photo path \(File name too long\)"),
])
def test_a_list_file_that_is_not_a_list_of_paths_is_refused_naming_it(tmp_path, capsys, content, message):
    photo(tmp_path / "ok.png")
    listing = tmp_path / "list.txt"
    listing.write_bytes(content)
    with pytest.raises(MaterialError, match=message.format(list=listing)):
        find_photos(listing)
    assert main(["capture-batch", str(listing), "-o", str(tmp_path / "out")]) == 1
    error = capsys.readouterr().err
    assert error.startswith(f"matview capture-batch: error: {listing}: ") and len(error.splitlines()) == 1
    assert len(error) < 300 and not (tmp_path / "out").exists()


def test_a_config_integer_of_thousands_of_digits_is_refused_naming_the_file(tmp_path, capsys):
    folder = models.save(models.build("tiny", "colocated"), tmp_path / "model")
    config = folder / "config.json"
    config.write_text(config.read_text().replace('"blocks_down": 2', '"blocks_down": 1' + "0" * 5000))
    with pytest.raises(models.CheckpointError, match=rf"{config}: not a checkpoint config \(an integer of more than "):
        models.load(folder)
    assert main(["capture", str(photo(tmp_path / "p.png")), "--model", str(folder), "-o", str(tmp_path / "out"),
                 "--num-seeds", "1", "--steps", "1", "--resolution", "32"]) == 1
    error = capsys.readouterr().err
    assert error.startswith(f"matview capture: error: {config}: ") and len(error) < 300 and not (tmp_path / "out").exists()
    official = official_copy(tmp_path)                                     # import-weights reads it as capture does
    text = (official / "config.json").read_text()
    (official / "config.json").write_text(text.replace('"in_channels": 16', '"in_channels": 1' + "6" * 5000))
    assert main(["import-weights", str(official), "-o", str(tmp_path / "imported")]) == 1
    error = capsys.readouterr().err
    assert error.startswith(f"matview import-weights: error: {official / 'config.json'}: not a checkpoint config (an integer")
    assert len(error) < 300 and not (tmp_path / "imported").exists()


def test_other_json_files_with_a_huge_integer_are_refused_naming_the_file(tmp_path):
    from matview.capture.selection import PairwiseRanker
    from matview.evaluation.compare import load_report

    huge = tmp_path / "huge.json"
    huge.write_text('{"format": 1' + "0" * 5000 + "}")
    with pytest.raises(ValueError, match=rf"^{huge}: cannot read a ranker JSON \(ValueError: Exceeds the limit"):
        PairwiseRanker.load(huge)
    with pytest.raises(MaterialError, match=rf"^{huge}: cannot read an eval report \(ValueError: Exceeds the limit"):
        load_report(huge)


@pytest.mark.parametrize("room", [0, 24 * 1024])                                  # none, or room for part of the file
@pytest.mark.parametrize("extension", [".png", ".exr", ".tif"])
def test_a_write_that_fills_the_disk_names_the_output_and_prints_no_library_line(tmp_path, mounted, capfd, extension,
                                                                                  room):
    disk = mounted(tmp_path / "disk")
    path = disk / f"r{extension}"
    fill(disk)
    os.truncate(disk / "filler", os.path.getsize(disk / "filler") - room)
    noise = np.random.default_rng(0).random((96, 96, 3), dtype=np.float32)
    with pytest.raises(MaterialError) as raised:
        write_image(path, noise)
    message = str(raised.value)
    assert message.startswith(f"{path}: writing failed") and ".tmp-" not in message, message
    printed = capfd.readouterr()
    assert printed.out == "" and printed.err == "", printed                     # no raw "libpng error:" line
    assert sorted(os.listdir(disk)) == ["filler"]

"""Issue 16, batch capture: photos from a folder or list, one capture folder each, resumable,
and disjoint shards over processes (RANK / WORLD_SIZE, as torchrun sets them)."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from matview.diffusion import models
from matview.capture.batch import RECORDS, SUMMARY, Shard, capture_batch, capture_names, find_photos, read_records
from matview.core.io import MaterialError, write_image
from matview.render import render_colocated
from tests.synthetic_materials import smooth_material

pytestmark = pytest.mark.usefixtures("one_torch_thread")
SETTINGS = dict(variant="colocated", num_seeds=1, steps=2, resolution=32, device="cpu")


@pytest.fixture()
def photos(tmp_path):
    folder = tmp_path / "photos"
    for index in range(5):
        photo = render_colocated(smooth_material(index, 32), 2.414).clamp(0, 1)
        write_image(folder / f"p{index}.png", photo.pow(1 / 2.2).permute(1, 2, 0))
    (folder / "notes.txt").write_text("not a photo")
    return folder


@pytest.fixture()
def model(tmp_path):
    return str(models.save(models.build("tiny", "colocated"), tmp_path / "model"))


def test_photos_come_from_a_folder_or_a_list(tmp_path, photos):
    assert [p.name for p in find_photos(photos)] == [f"p{i}.png" for i in range(5)]
    listing = tmp_path / "list.txt"
    listing.write_text("# two of them\nphotos/p3.png\n\nphotos/p1.png\n")
    assert [p.name for p in find_photos(listing)] == ["p3.png", "p1.png"]
    listing.write_text("photos/p3.png\nphotos/missing.png\n")
    with pytest.raises(MaterialError, match="missing.png"):
        find_photos(listing)
    (tmp_path / "other").mkdir()
    write_image(tmp_path / "other" / "p3.jpg", [[[0.5, 0.5, 0.5]]])
    listing.write_text("photos/p3.png\nother/p3.jpg\nphotos/p1.png\nphotos/p3.png\n")
    with pytest.raises(MaterialError, match="p3.png is listed more than once"):
        find_photos(listing)
    assert [p.name for p in Shard(1, 2).take(find_photos(photos))] == ["p1.png", "p3.png"]


def test_photos_of_one_name_get_folders_that_tell_them_apart(tmp_path):
    """MaterialGAN-style folders each hold photos/00.png; a.jpg may sit beside a.png."""
    paths = [tmp_path / "book2" / "photos" / "00.png", tmp_path / "tile" / "photos" / "00.png",
             tmp_path / "tile" / "photos" / "01.png", tmp_path / "x" / "a.jpg", tmp_path / "x" / "a.png"]
    for path in paths:
        write_image(path, [[[0.5, 0.5, 0.5]]])
    names = capture_names(paths)
    assert list(names.values()) == ["book2-photos-00", "tile-photos-00", "01", "a-jpg", "a-png"]
    assert capture_names(paths) == names                                    # the same list, the same folders
    listing = tmp_path / "list.txt"
    listing.write_text("\n".join(str(path.relative_to(tmp_path)) for path in paths))
    assert capture_names(find_photos(listing)) == {tmp_path / path.relative_to(tmp_path): name
                                                   for path, name in names.items()}


def test_a_rerun_resumes_after_an_interruption(tmp_path, photos, model):
    from matview.capture import capture

    out, calls = tmp_path / "out", []

    def interrupted_after_two(photo, **kwargs):
        if len(calls) == 2:
            raise KeyboardInterrupt
        calls.append(photo.name)
        return capture(photo, **kwargs)

    with pytest.raises(KeyboardInterrupt):
        capture_batch(find_photos(photos), out, capture=interrupted_after_two, progress=False, model=model, **SETTINGS)
    assert [r["name"] for r in read_records(out)] == ["p0", "p1"]
    (out / RECORDS / "p1.json").unlink()            # killed between the capture and its record: redone
    seen = []
    done = capture_batch(find_photos(photos), out, progress=False, model=model,
                         on_photo=lambda name, what: seen.append((name, what.split()[0])), **SETTINGS)
    assert [r["name"] for r in done] == ["p1", "p2", "p3", "p4"] and ("p0", "skipped") in seen
    rows = (out / SUMMARY).read_text().splitlines()
    assert rows[0].split("\t") == ["name", "photo", "seeds", "chosen_seed", "render_error", "seconds", "error"]
    assert [row.split("\t")[0] for row in rows[1:]] == ["p0", "p1", "p2", "p3", "p4"]
    assert (out / "p4" / "seed-0000" / "diffuse.png").is_file()


def test_two_processes_take_disjoint_shards(tmp_path, photos, model):
    out = tmp_path / "out"
    command = [sys.executable, "-m", "matview.cli", "capture-batch", str(photos), "-o", str(out), "--model", model,
               "--num-seeds", "1", "--steps", "2", "--resolution", "32", "--device", "cpu", "--quiet"]
    runs = [subprocess.Popen(command, env={**os.environ, "RANK": str(rank), "WORLD_SIZE": "2", "LOCAL_RANK": str(rank),
                                           "OMP_NUM_THREADS": "1"}, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
            for rank in range(2)]
    outputs = [run.communicate(timeout=300) for run in runs]
    assert all(run.returncode == 0 for run in runs), outputs
    records = {r["name"]: r["rank"] for r in read_records(out)}
    assert records == {"p0": 0, "p1": 1, "p2": 0, "p3": 1, "p4": 0}
    assert len((out / SUMMARY).read_text().splitlines()) >= 1 + 3       # each rank's last summary has its own
    rerun = subprocess.run(command, env={**os.environ, "OMP_NUM_THREADS": "1"}, capture_output=True, text=True, timeout=300)
    assert rerun.returncode == 0 and "captured 0 photo(s) now; 5 of 5 complete" in rerun.stdout
    assert len((out / SUMMARY).read_text().splitlines()) == 1 + 5
    assert json.loads((out / RECORDS / "p3.json").read_text())["seeds"] == [0]

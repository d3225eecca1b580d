"""Fault tests, second pass (issue 27): hostile names through capture-batch and export, mounts and
the working folder under a capture's output, exports over a user's files, unreadable photos in a
batch. Each test reproduces a defect the fault probe found; see docs/reliability.md.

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
from synthetic_materials import smooth_material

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

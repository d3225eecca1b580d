"""`matview capture-batch FOLDER_OR_LIST -o OUT`: capture every photo, resumable, sharded over ranks."""

from __future__ import annotations

import argparse
import sys
import warnings
from pathlib import Path

from matview.cli.arguments import output_folder
from matview.cli.capture import add_capture_options, camera_distance_of, capture_arguments
from matview.core import variants
from matview.core.io import MaterialError

DESCRIPTION = """\
Capture every photo of a folder (its .jpg/.png/.tif/.exr files) or of a list file (one path per
line, relative to the list) into OUT/NAME/ (NAME: the photo's file name without extension; photos
of one name from different folders are told apart by their folders, e.g. materialgan-book2-
photos-00 for materialgan-book2/photos/00.png), exactly as `matview capture PHOTO -o OUT/NAME` would, and write OUT/summary.tsv (photo, seeds,
chosen seed, render error, seconds, error). Complete captures are skipped, so rerunning the same
command after an interruption resumes where it stopped; a photo captured with other settings
(seeds, resolution, steps, ...) is captured again. A photo that cannot be captured (unreadable,
not an image) is recorded in the summary and the batch goes on; the command then exits with
status 1, and the next run tries it again. Photo names that would not make a plain folder name
(..., .records, summary.tsv) are escaped with "_".

Across processes and machines: under torchrun each rank takes every WORLD_SIZE-th photo (on
cuda:LOCAL_RANK when there are GPUs), e.g. on 4 machines with 8 GPUs each:
  torchrun --nnodes 4 --nproc-per-node 8 --node-rank K --master-addr HOST \\
      -m matview.cli capture-batch photos/ -o captures/
(only RANK, WORLD_SIZE and LOCAL_RANK are read; no process group is needed).

examples:
  matview capture-batch photos/ -o captures/ --num-seeds 10
  matview capture-batch list.txt -o captures/ --photo-guidance 0 --resolution 256   # plain sampling, 3x faster"""


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser("capture-batch", help="capture every photo of a folder or list (resumable; "
                                   "torchrun shards it over processes and machines)", description=DESCRIPTION,
                                   formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("source", type=Path, metavar="FOLDER_OR_LIST", help="a folder of photos or a text file listing them")
    parser.add_argument("-o", "--out", type=output_folder, required=True, metavar="OUT",
                        help="output folder: OUT/NAME/ per photo, OUT/summary.tsv")
    add_capture_options(parser)
    parser.add_argument("--quiet", action="store_true", help="no progress bar or per-photo lines")
    parser.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    import torch

    from matview.capture.batch import Shard, capture_batch, find_photos, read_records

    variant = variants.get(args.variant)
    if variant.photos_needed != 1:
        raise ValueError(f"capture-batch takes one photo per capture; {variant} pairs need `matview capture`")
    shard = Shard.from_environment()
    photos = find_photos(args.source)
    kwargs = capture_arguments(args, camera_distance_of(args))
    if kwargs["device"] is None and torch.cuda.is_available():
        kwargs["device"] = f"cuda:{shard.local_rank % torch.cuda.device_count()}"
    prefix = f"[rank {shard.rank}/{shard.world_size}] " if shard.world_size > 1 else ""

    def report(name: str, what: str) -> None:
        if not args.quiet:
            print(f"{prefix}{name}: {what}", file=sys.stderr, flush=True)

    with warnings.catch_warnings():
        warnings.simplefilter("once")
        done = capture_batch(photos, args.out, shard=shard, progress=not args.quiet, on_photo=report, **kwargs)
    failed = [record for record in done if record.get("error") is not None]
    complete = len(read_records(args.out))
    summary = Path(args.out) / "summary.tsv"
    print(f"{prefix}captured {len(done) - len(failed)} photo(s) now; {complete} of {len(photos)} complete in {args.out} "
          f"(summary: {summary})")
    if failed:
        raise MaterialError(f"{prefix}{len(failed)} of {len(shard.take(photos))} photo(s) failed (recorded in {summary}; "
                            "rerunning the command tries them again):\n" + "\n".join(f"  {r['error']}" for r in failed))
    return 0

"""The explorer's sampling run, with no widgets: `SamplingRun` (a part of
`matview.app.state.ExplorerState`) runs the capture in a worker thread, streams each step's x0
estimate into the replicate cards, tracks progress and time left, cancels, and ranks a cancelled
run's last estimates so they may be picked."""

from __future__ import annotations

import threading
import time
import traceback
from pathlib import Path
from typing import Any, Callable

import numpy as np
from traitlets import Any as AnyTrait
from traitlets import Float, HasTraits

from matview.app import runs
from matview.app.replicates import PartialResult, ReplicateCard, clean_svbrdf, svbrdf_from_model_space, to_numpy
from matview.app.settings import SAMPLER_SETTINGS, explorer_wording
from matview.core.settings import CaptureSettings
from matview.core.variants import Variant


class SamplingCancelled(Exception):
    """Raised from the capture callback to stop a run that `cancel()` (or a new run) ended."""


def rank_estimates(maps: np.ndarray, photos: list[Path], variant: Variant, camera_distance: float,
                   framing: Any = None) -> np.ndarray:
    """Render errors (N,) of (N, 10, H, W) maps against the photos (framed as capture frames
    them, `matview.core.framing.Framing`), by the capture's ranking step
    (`matview.capture.pipeline.rank_maps`)."""
    import torch

    from matview.capture.pipeline import rank_maps
    from matview.core.settings import EXPLORER

    framed = {} if not framing else dict(crop=framing.crop, corners=framing.corners, white_balance=framing.white_balance)
    settings = EXPLORER.replace(variant=variant, camera_distance=camera_distance, **framed)
    stack = torch.from_numpy(np.ascontiguousarray(maps, dtype=np.float32))
    return rank_maps(stack, photos, settings).render_errors.numpy()


class SamplingRun(HasTraits):
    """A capture in a worker thread, streamed into `cards`. A part of `ExplorerState`: it uses
    the state's lock, log, cards, settings (`capture_settings`, `model_id`) and the input checks,
    `sampler` (capture's signature), `ranker` (None, or what measures a cancelled run's render errors) and `_models` (`matview.app.model_cache`)."""

    first_preview_seconds = Float(None, allow_none=True, help="time from start_sampling to the first x0 estimate")
    overall_progress = Float(0.0, help="fraction of the run's sampler steps done over all cards, 0..1")
    seconds_left = Float(None, allow_none=True, help="estimated time to the end of the sampling (None: unknown)")
    result = AnyTrait(None, allow_none=True, help="the last finished CaptureResult")

    def start_sampling(self) -> threading.Thread:
        """Start a capture in a worker thread and return the thread. Cards for every seed
        appear at once; each sampler step replaces their maps with the current x0 estimate.
        A run still going is cancelled first (the new one waits for it to stop)."""
        photos = [Path(p) for p in self.photos]
        try:
            if not photos:
                raise ValueError("no input photo: type a photo path or upload one")
            missing = [str(p) for p in photos if not p.is_file()]
            if missing:
                raise FileNotFoundError(f"input photo not found: {', '.join(missing)}")
        except Exception as error:
            self._show_error(f"sampling failed: {type(error).__name__}: {error}")
            raise
        if not self._check_input():
            raise ValueError(self.error)
        with self._lock:
            if self._following is not None:  # the run of another page shown here: this one replaces it
                self.cancel()
                self._stop_following()
            previous = self._thread
            self._cancel.set()
            self._run_id += 1
            run_id = self._run_id
            cancel = threading.Event()
            self._cancel = cancel
            seeds, steps = self.seeds, self.steps
            self.result = None
            self.selection = None
            self.last_pick = {}
            self._active_pick = None
            self.first_preview_seconds = None
            self.overall_progress, self.seconds_left = 0.0, None
            self.cards = [ReplicateCard(seed=seed, steps=steps) for seed in seeds]
            if self.compare_seed not in seeds:
                self.compare_seed = None
            self._run_settings = dict(inputs=[str(p.resolve()) for p in photos], variant=self.variant,
                                      model_id=self.model_id, steps=steps, camera_distance=float(self.camera_distance),
                                      photo_guidance=float(self.photo_guidance))
            self.running = True
            self.error = ""
            self.status = f"sampling {len(seeds)} seed(s), {steps} steps"
            chosen = self.capture_settings()
            settings = dict(model=self.model, **{name: getattr(chosen, name) for name in SAMPLER_SETTINGS})
            cards = {card.seed: card for card in self.cards}
            writer = self._persisted("writing the run to disk", lambda: runs.RunWriter(
                self.workdir, settings=dict(self._run_settings), seeds=seeds, steps=steps, photos=list(self.photos),
                variant=self.variant))
            self._run_folder = str(writer.folder) if writer is not None else None
            thread = threading.Thread(target=self._run, name=f"matview-capture-{run_id}", daemon=True,
                                      args=(run_id, cancel, previous, cards, photos, settings, time.perf_counter(), writer, chosen))
            self._thread = thread
        self.log_message(f"sampling seeds {seeds[0]}..{seeds[-1]} with model {self.model_id}, {steps} steps")
        thread.start()
        return thread

    def cancel(self, *, followed: bool = True) -> None:
        """Stop the running capture after its current step; the cards keep their last estimate.
        A run of another page that this one follows is asked to stop too (`followed`)."""
        with self._lock:
            if self.running and self._following is not None:
                if followed and self._run_folder is not None:
                    self._persisted("asking the other page's run to stop", runs.request_cancel, self._run_folder)
                    self.status = "cancelling"
            elif self.running:
                self._cancel.set()
                self.status = "cancelling"

    def _persisted(self, action: str, function: Callable, *args, **kwargs) -> Any:
        """Run a write of the run folder; a failure (a full disk) goes to the log, not into the run."""
        try:
            return function(*args, **kwargs)
        except Exception as error:
            self.log_message(f"{action} failed: {type(error).__name__}: {error}")
            return None

    def wait(self, timeout: float | None = None) -> bool:
        """Block until the current run ends; True if it has."""
        thread = self._thread
        if thread is not None:
            thread.join(timeout)
            return not thread.is_alive()
        return True

    def _run(self, run_id: int, cancel: threading.Event, previous: threading.Thread | None,
             cards: dict[int, ReplicateCard], photos: list[Path], settings: dict, started: float,
             writer: runs.RunWriter | None = None, chosen: CaptureSettings | None = None) -> None:
        if previous is not None:
            previous.join()

        def cancelled() -> bool:
            return cancel.is_set() or (writer is not None and writer.cancel_requested())

        def persist(force: bool = False) -> None:
            nonlocal writer
            if writer is None:
                return
            written = self._persisted("writing the run to disk", writer.update,
                                      {seed: card.maps for seed, card in cards.items()},
                                      {seed: card.step for seed, card in cards.items()},
                                      self.overall_progress, self.seconds_left, force=force)
            if written is None:
                writer = None  # could not write: the run goes on in this page only

        def on_step(info: dict) -> None:
            if cancelled():
                raise SamplingCancelled()
            maps = svbrdf_from_model_space(info["denoised"])
            step = int(info["i"]) + 1
            for seed, replicate in zip(info["seeds"], maps):
                card = cards.get(int(seed))
                if card is not None:
                    with card.hold_trait_notifications():
                        card.step = step
                        card.progress = min(1.0, step / max(card.steps, 1))
                        card.set_maps(replicate)
            elapsed = time.perf_counter() - started
            done = sum(card.progress for card in cards.values()) / max(len(cards), 1)
            with self.hold_trait_notifications():
                self.overall_progress = done
                self.seconds_left = elapsed * (1.0 - done) / done if done > 0 else None
            note_first_estimate()
            persist()

        def on_preview(info: dict) -> None:
            """The first replicates' estimates while the first step still runs for the others."""
            if cancelled():
                raise SamplingCancelled()
            for seed, replicate in zip(info["seeds"], svbrdf_from_model_space(info["denoised"])):
                card = cards.get(int(seed))
                if card is not None and card.maps is None:
                    card.set_maps(replicate)
            note_first_estimate()
            persist()

        def note_first_estimate() -> None:
            if self.first_preview_seconds is None:
                self.first_preview_seconds = time.perf_counter() - started
                self.log_message(f"first live estimate after {self.first_preview_seconds:.2f} s")

        kwargs = {key: value for key, value in settings.items() if value is not None}
        kwargs["preview"] = on_preview
        chosen_label = None
        photo_arg = photos[0] if len(photos) == 1 else photos
        def finish(status: str, message: str, result: Any = None) -> None:
            if writer is None:
                return
            seeds = sorted(cards)
            ranked = result is not None
            maps = None
            if all(cards[seed].maps is not None for seed in seeds):
                maps = np.stack([cards[seed].maps for seed in seeds])
            errors = ranks = features = None
            if ranked:
                order = {int(seed): index for index, seed in enumerate(result.seeds)}
                index = [order[seed] for seed in seeds]
                errors = to_numpy(result.render_errors).reshape(-1)[index]
                ranks = to_numpy(result.ranks).reshape(-1).astype(int)[index]
                features = {name: [float(values[i]) for i in index] for name, values in
                            (getattr(result, "features", None) or {}).items()}
            self._persisted("writing the run to disk", lambda: writer.finish(
                status, message, maps=maps, render_errors=errors, ranks=ranks, features=features,
                step={seed: card.step for seed, card in cards.items()}))

        try:
            if cancelled():
                raise SamplingCancelled()
            if self._models is not None:
                kwargs["model"], chosen_label = self._models.get(settings["model"], settings["variant"], self.log_message)
            result = self.sampler(photo_arg, callback=on_step, progress=False, on_warning=self.log_message, **kwargs)
        except SamplingCancelled:
            self._finish(run_id, "cancelled", "sampling cancelled")
            finish("cancelled", "sampling cancelled", self._rank_cancelled(run_id, cards, photos, settings=chosen))
            return
        except Exception as error:
            detail = explorer_wording(traceback.format_exception_only(type(error), error)[-1].strip())
            self._finish(run_id, "error", f"sampling failed: {detail}")
            finish("error", f"sampling failed: {detail}")
            return
        label = chosen_label or (getattr(result, "settings", None) or {}).get("model")
        if settings["model"] is None and isinstance(label, str) and label:  # what capture chose for "the default model"
            with self._lock:
                if run_id == self._run_id:
                    self._run_settings["model_id"] = label
            if writer is not None:
                writer.record["settings"]["model_id"] = label
        self._apply_result(result, cards)
        seconds = time.perf_counter() - started
        finish("done", f"sampling done in {seconds:.1f} s", result)
        self._finish(run_id, "done", f"sampling done in {seconds:.1f} s", result=result)

    def _rank_cancelled(self, run_id: int, cards: dict[int, ReplicateCard], photos: list[Path], *,
                        camera_distance: float | None = None, status: str = "cancelled",
                        settings: CaptureSettings | None = None) -> PartialResult | None:
        """Rank a cancelled run's last estimates (complete maps for every seed) by the capture's
        own ranking step (`matview.capture.pipeline.rank_maps`: the run's `ranking`, render
        errors and features), so they can be picked like a finished run's replicates. settings:
        the run's (default the current ones); `ranker`, where given, measures the render errors.
        Returns the ranking (None: none)."""
        if run_id != self._run_id or not cards or any(card.maps is None for card in cards.values()):
            return None
        seeds = sorted(cards)
        stack = np.stack([cards[seed].maps for seed in seeds])
        try:
            import torch

            from matview.capture.pipeline import rank_maps

            settings = settings if settings is not None else self.capture_settings()
            if camera_distance is not None:
                settings = settings.replace(camera_distance=float(camera_distance))
            errors = None
            if self.ranker is not None:
                framing = self.framing()
                errors = np.asarray(self.ranker(stack, photos, settings.variant, settings.camera_distance,
                                                **({"framing": framing} if framing else {})), dtype=np.float32)
            ranked = rank_maps(torch.from_numpy(np.ascontiguousarray(stack, dtype=np.float32)), photos, settings,
                               errors=errors)
        except Exception as error:
            self.log_message(f"ranking the {status} run's estimates failed: {type(error).__name__}: {error}")
            return None
        errors, ranks = to_numpy(ranked.render_errors).reshape(-1), ranked.ranks.numpy().astype(np.int64)
        result = PartialResult(replicates=stack, seeds=seeds, render_errors=errors, ranks=ranks, features=ranked.features)
        with self._lock:
            if run_id != self._run_id:
                return None
            for index, (seed, error, rank) in enumerate(zip(seeds, errors, ranks)):
                with cards[seed].hold_trait_notifications():
                    cards[seed].features = {name: float(values[index]) for name, values in ranked.features.items()}
                    cards[seed].render_error, cards[seed].rank, cards[seed].pickable = float(error), int(rank), True
            self.result = result
            self.status = status
        self.log_message(f"the {status} run's estimates are ranked and may be picked")
        return result

    def _apply_result(self, result: Any, cards: dict[int, ReplicateCard]) -> None:
        replicates = clean_svbrdf(to_numpy(result.replicates))
        errors = to_numpy(result.render_errors).reshape(-1)
        ranks = to_numpy(result.ranks).reshape(-1).astype(int)
        features = getattr(result, "features", None) or {}
        for index, (seed, maps, error, rank) in enumerate(zip(result.seeds, replicates, errors, ranks)):
            card = cards.get(int(seed))
            if card is None:
                continue
            with card.hold_trait_notifications():
                card.set_maps(maps)
                card.features = {name: float(values[index]) for name, values in features.items()}
                card.render_error = float(error)
                card.rank = int(rank)
                card.step = card.steps
                card.progress = 1.0
                card.done = True
                card.pickable = True

    def _finish(self, run_id: int, status: str, message: str, result: Any = None) -> None:
        with self._lock:
            if run_id != self._run_id:
                return
            if result is not None:
                self.result = result
            self.running = False
            self.status = status
            self.seconds_left = None
            if status == "done":
                self.overall_progress = 1.0
            if status == "error":
                self.error = message
        self.log_message(message)

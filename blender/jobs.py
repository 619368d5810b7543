"""Long jobs (fit, transfer) that run synchronously headless and as a cancellable modal
operator in the UI.

A job is a generator running on Blender's main thread.  It yields

* :class:`Step` ``(fraction, message)`` after a chunk of main-thread work (reading a frame), or
* :class:`Work` ``(fn)`` for the heavy numerical part: ``fn(progress)`` is called (in a worker
  thread in the UI) and its return value is sent back into the generator.

``progress(fraction, message)`` raises :class:`~.errors.Cancelled` once cancel was requested.
The generator changes the scene only after its last ``Work`` returned, so cancelling (closing
the generator) leaves the scene as it was; restoring the current frame is done by the
generator's own ``finally`` blocks.
"""
from __future__ import annotations

import threading
import time

from .errors import Cancelled


class Step:
    __slots__ = ("fraction", "message")

    def __init__(self, fraction, message=""):
        self.fraction, self.message = float(fraction), str(message)


class Work:
    __slots__ = ("fn", "label")

    def __init__(self, fn, label="Computing"):
        self.fn, self.label = fn, label


def read_frames_stepwise(scene, view_layer, obj, frames, role, share=1.0, start=0.0, out=None, shift=None,
                         reader=None):
    """Generator for the jobs: read ``obj``'s world-space vertices at every frame, one
    :class:`Step` per frame (progress from ``start`` to ``start + share`` of the job), and return
    them ``(k, n, 3)`` (``X = yield from read_frames_stepwise(...)``). The reader is closed at
    once, also on cancel (its temporary scene is removed, unless it is the job's ``reader``, which
    the job's own ``with`` removes), and the scene's frame is restored.
    ``out``: a float64 buffer of at least ``(k, n, 3)`` to read into (a job reuses one for all its
    batches: no fresh memory per batch); ``shift`` ``(3,)``: subtracted from every vertex;
    ``reader``: the job's ``geometry.frame_reader`` (one temporary reader scene for all its batches)."""
    import numpy as np

    from . import geometry, live_guard
    X = np.empty((len(frames), len(obj.data.vertices), 3)) if out is None else out[:len(frames)]
    old = (scene.frame_current, scene.frame_subframe)
    with live_guard.paused():  # no live-preview solve for the frames a job steps through
        frames_read = geometry.iter_frames(scene, view_layer, obj, frames, role, out=X, shift=shift, reader=reader)
        try:
            for i, _ in frames_read:
                yield Step(start + share * (i + 1) / len(frames), f"Reading {role} frame {frames[i]}")
        finally:
            frames_read.close()
            if (scene.frame_current, scene.frame_subframe) != old:
                scene.frame_set(old[0], subframe=old[1])
    return X


class Progress:
    """Thread-safe progress state shared between the worker and the modal operator."""

    def __init__(self, report=None):
        self.fraction = 0.0
        self.message = ""
        self.cancel_requested = False
        self._report = report

    def __call__(self, fraction, message=""):
        self.fraction = float(fraction)
        self.message = str(message)
        if self._report is not None:
            self._report(self.fraction, self.message)
        if self.cancel_requested:
            raise Cancelled("Cancelled by the user")


def run_sync(gen, report=None):
    """Run a job generator to completion on this thread; returns the generator's return value."""
    progress = Progress(report)
    value = None
    try:
        while True:
            item = gen.send(value)
            value = None
            if isinstance(item, Work):
                value = item.fn(progress)
            elif isinstance(item, Step):
                progress(item.fraction, item.message)
    except StopIteration as stop:
        return stop.value
    finally:
        gen.close()


class ModalRunner:
    """Drives a job generator from a modal operator's TIMER events.

    ``tick()`` returns ``None`` while running, or ``('FINISHED', value)`` /
    ``('CANCELLED', None)``; exceptions from the job propagate out of ``tick()``.
    """

    def __init__(self, gen):
        self.gen = gen
        self.progress = Progress()
        self._value = None
        self._thread = None
        self._result = None
        self._error = None
        self.started = time.perf_counter()

    def cancel(self):
        self.progress.cancel_requested = True

    def _run_work(self, fn):
        try:
            self._result = fn(self.progress)
        except BaseException as exc:  # handed to the main thread
            self._error = exc

    def tick(self, budget_s=0.05):
        t_end = time.perf_counter() + budget_s
        try:
            while True:
                if self._thread is not None:
                    if self._thread.is_alive():
                        return None
                    self._thread = None
                    if self._error is not None:
                        err, self._error = self._error, None
                        raise err
                    self._value, self._result = self._result, None
                if self.progress.cancel_requested:
                    raise Cancelled("Cancelled by the user")
                item = self.gen.send(self._value)
                self._value = None
                if isinstance(item, Work):
                    self.progress.message = item.label
                    self._thread = threading.Thread(target=self._run_work, args=(item.fn,), daemon=True)
                    self._thread.start()
                    return None
                if isinstance(item, Step):
                    self.progress.fraction, self.progress.message = item.fraction, item.message
                if time.perf_counter() > t_end:
                    return None
        except StopIteration as stop:
            self.gen.close()
            return ('FINISHED', stop.value)
        except Cancelled:
            self.gen.close()
            return ('CANCELLED', None)
        except BaseException:
            self.gen.close()
            raise

    @property
    def busy_in_thread(self):
        return self._thread is not None and self._thread.is_alive()

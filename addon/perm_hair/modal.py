"""Long work without freezing Blender (bpy layer): a worker thread for the native call, a modal timer for its
progress in the status bar, Esc to cancel (core/fitting.py's FitJob does the threading, bpy-free).

`synchronous=True` (and any run in background mode or without a window) waits for the same job: progress lines on
stdout in background mode, `time_limit` seconds and Ctrl-C stop it as Esc would. Every input is checked in
prepare() before the long work; results are applied only after it succeeded, so on cancel or error
the scene is left as it was and the operator reports.
"""
import sys
import time

import bpy
from bpy.props import BoolProperty, FloatProperty, IntProperty

from .core import fitting, native

ERRORS = (ValueError, RuntimeError, OSError, KeyError, TypeError)
jobs = []  # the running jobs (one per operator instance); cancelled when the add-on is disabled


class BackgroundJob:
    """Operator mix-in: long native work in a worker thread. Subclasses implement prepare(context) -> (work,
    apply, label); work(progress, cancel) runs in the worker (no bpy; None: nothing long to do), apply(context,
    result) -> message on the main thread. The status bar shows progress, Esc cancels, a failure or cancel changes nothing."""
    synchronous: BoolProperty(name="Synchronous", default=False, options={"HIDDEN", "SKIP_SAVE"},
                              description="Run without the modal loop (headless scripts, tests)")
    cancel_after: IntProperty(name="Cancel after", default=0, min=0, options={"HIDDEN", "SKIP_SAVE"},
                              description="Tests: cancel after this many steps, as Esc would (0 = never)")
    time_limit: FloatProperty(name="Time limit", default=0.0, min=0.0, unit="TIME_ABSOLUTE", options={"SKIP_SAVE"},
                              description="Stop after this many seconds, as Esc would (0: none); headless "
                                          "scripts stop with Ctrl-C too")

    def execute(self, context):
        if native.load() is None:
            self.report({"ERROR"}, native.status())
            return {"CANCELLED"}
        try:
            work, self._apply, self._label = self.prepare(context)
        except ERRORS as err:
            self.report({"ERROR"}, "%s: %s" % (self.bl_label, err))
            return {"CANCELLED"}
        quick = work is None  # nothing long to do (e.g. a head registered before): apply at once
        self._job = fitting.FitJob(work or (lambda progress, cancel: None), cancel_after=self.cancel_after)
        if quick:
            self._job.run_sync()
            return self._finish(context)
        if self.synchronous or bpy.app.background or context.window is None:
            self._run_blocking()
            return self._finish(context)
        self._job.start()
        jobs.append(self._job)
        wm = context.window_manager
        self._timer = wm.event_timer_add(0.2, window=context.window)
        wm.modal_handler_add(self)
        wm.progress_begin(0, 100)
        self._status(context, "%s: starting (Esc cancels)" % self._label)
        return {"RUNNING_MODAL"}

    def _run_blocking(self):
        """The job in its worker while this (main) thread waits: progress lines on stdout in background mode
        (every 10 % or 5 s), the time limit, and Ctrl-C (KeyboardInterrupt while waiting) cancel it."""
        job = self._job.start()
        t0, shown, last = time.monotonic(), -1, 0.0
        verbose = bpy.app.background
        while not job.done:
            try:
                job.join(0.1)
            except KeyboardInterrupt:
                job.cancel()
                print("%s: interrupted; stopping" % self._label)
            now = time.monotonic()
            if self.time_limit > 0 and now - t0 > self.time_limit and not job.cancel_event.is_set():
                job.cancel()
                print("%s: time limit of %g s reached; stopping" % (self._label, self.time_limit))
            tenth = int(10 * job.fraction)
            if verbose and job.text and (tenth > shown or now - last >= 5.0):
                print("%s: %3d %%  %s  (%.0f s)" % (self._label, int(100 * job.fraction), job.text, now - t0))
                sys.stdout.flush()
                shown, last = tenth, now
        job.join()
        if job.cancelled and self.time_limit > 0 and time.monotonic() - t0 > self.time_limit:
            self._timed_out = True

    def _status(self, context, text):
        ws = getattr(context, "workspace", None)
        if ws is not None:
            ws.status_text_set(text)

    def modal(self, context, event):
        job = self._job
        if event.type == "ESC" and event.value == "PRESS":
            job.cancel()
        if self.time_limit > 0 and job.started is not None and time.monotonic() - job.started > self.time_limit \
                and not job.cancel_event.is_set():
            job.cancel()
            self._timed_out = True
        if event.type != "TIMER" and not job.done:
            return {"PASS_THROUGH"}
        context.window_manager.progress_update(int(100 * job.fraction))
        self._status(context, "%s: %s (Esc cancels)%s" % (self._label, job.text or "starting",
                                                           "  cancelling..." if job.cancel_event.is_set() else ""))
        if not job.done:
            return {"PASS_THROUGH"}
        wm = context.window_manager
        wm.event_timer_remove(self._timer)
        wm.progress_end()
        self._status(context, None)
        if job in jobs:
            jobs.remove(job)
        return self._finish(context)

    def cancel(self, context):  # Blender ends the operator (file load, quit): stop the worker too
        self._job.cancel()
        self._job.join(5.0)

    def _finish(self, context):
        job = self._job
        if job.cancelled:  # (a native call stopped by its progress callback raises: a cancel, not an error)
            why = "time limit reached" if getattr(self, "_timed_out", False) else "cancelled"
            self.report({"WARNING"}, "%s: %s; nothing was changed" % (self._label, why))
            return {"CANCELLED"}
        if job.error is not None:
            self.report({"ERROR"}, "%s: %s" % (self._label, job.error))
            return {"CANCELLED"}
        try:
            message = self._apply(context, job.result)
        except ERRORS as err:
            self.report({"ERROR"}, "%s: %s" % (self._label, err))
            return {"CANCELLED"}
        self.report({"INFO"}, "%s: %s" % (self._label, message))
        return {"FINISHED"}

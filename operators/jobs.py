"""Fit and Transfer operators: synchronous when executed (headless / scripts), modal with
progress and Esc-cancel when invoked from the UI."""
from __future__ import annotations

import bpy

from ..blender import pipeline, pointcache
from ..blender.errors import Cancelled
from ..blender.jobs import ModalRunner, run_sync
from . import polls, reports


# While a job runs, only view navigation reaches the rest of Blender: undo/redo, deleting
# objects, mode switches ... could free or change the IDs the job holds.
NAVIGATION_EVENTS = frozenset({'MIDDLEMOUSE', 'WHEELUPMOUSE', 'WHEELDOWNMOUSE', 'WHEELINMOUSE',
                               'WHEELOUTMOUSE', 'TRACKPADPAN', 'TRACKPADZOOM', 'MOUSEMOVE',
                               'INBETWEEN_MOUSEMOVE', 'NDOF_MOTION'})

REMOVED_MESSAGE = "An object or mesh the job uses was removed while it ran: the job stopped"


def tick_outcome(runner):
    """One step of ``runner``: ``None`` while it runs, else ``(status, level, message, value)``
    for the operator to report (``level`` None: report ``done_message(value)`` as INFO).

    Input errors (DeformationTransferError), running out of memory (MemoryError) and IDs removed
    under the job (ReferenceError) become an ERROR report; other exceptions propagate (bugs).
    """
    try:
        res = runner.tick()
    except reports.USER_ERRORS as exc:
        return {'CANCELLED'}, 'ERROR', reports.message(exc), None
    except ReferenceError:
        return {'CANCELLED'}, 'ERROR', REMOVED_MESSAGE, None
    if res is None:
        return None
    state, value = res
    if state == 'CANCELLED':
        return {'CANCELLED'}, 'WARNING', "Cancelled: nothing was changed", None
    return {'FINISHED'}, None, "", value


class JobOperator:
    bl_options = {'REGISTER', 'UNDO'}
    _runner = None
    _timer = None

    # subclasses: make_job(context) -> generator; done_message(result) -> str;
    # optionally warnings(context, result) -> list of str, reported after a successful run
    @classmethod
    def poll(cls, context):
        return polls.has_scene(cls, context)

    def execute(self, context):
        try:
            result = run_sync(self.make_job(context))
        except Cancelled:
            self.report({'WARNING'}, "Cancelled")
            return {'CANCELLED'}
        except reports.USER_ERRORS as exc:  # one-line input errors (operators/reports.py)
            return reports.cancelled(self, exc)
        except ReferenceError:
            self.report({'ERROR'}, REMOVED_MESSAGE)
            return {'CANCELLED'}
        self._report_done(context, result)
        return {'FINISHED'}

    def warnings(self, context, result):
        return []

    def _report_done(self, context, result):
        self.report({'INFO'}, self.done_message(result))
        for text in self.warnings(context, result):
            self.report({'WARNING'}, text)

    def invoke(self, context, event):
        if bpy.app.background or context.window is None:
            return self.execute(context)
        self._runner = ModalRunner(self.make_job(context))
        status = self._step(context)
        if status is not None:
            return status
        wm = context.window_manager
        self._timer = wm.event_timer_add(0.05, window=context.window)
        wm.modal_handler_add(self)
        wm.progress_begin(0, 100)
        return {'RUNNING_MODAL'}

    def _step(self, context):
        try:
            out = tick_outcome(self._runner)
        except Exception:
            self._end(context)
            raise
        if out is None:
            return None
        self._end(context)
        status, level, message, value = out
        if level is None:
            self._report_done(context, value)
        elif status == {'CANCELLED'} and level == 'WARNING':
            return self._cancelled(message)
        else:
            self.report({level}, message)
        return status

    def _cancelled(self, message):
        """Esc while the job ran: by default nothing was changed (a job writes only at its end)."""
        self.report({'WARNING'}, message)
        return {'CANCELLED'}

    def _end(self, context):
        wm = context.window_manager
        if self._timer is not None:
            wm.event_timer_remove(self._timer)
            self._timer = None
            wm.progress_end()
        if context.workspace is not None:
            context.workspace.status_text_set(None)

    def modal(self, context, event):
        if event.type == 'ESC' and event.value == 'PRESS':
            self._runner.cancel()
        if event.type != 'TIMER' and not self._runner.progress.cancel_requested:
            # navigation passes; everything else (Ctrl+Z, delete, ...) is swallowed
            return {'PASS_THROUGH'} if event.type in NAVIGATION_EVENTS else {'RUNNING_MODAL'}
        status = self._step(context)
        if status is not None:
            return status
        p = self._runner.progress
        context.window_manager.progress_update(int(100 * min(max(p.fraction, 0.0), 1.0)))
        if context.workspace is not None:
            context.workspace.status_text_set(f"{self.bl_label}: {p.message} ({100 * p.fraction:.0f}%) - Esc to cancel")
        return {'RUNNING_MODAL'}


class DT_OT_fit(JobOperator, bpy.types.Operator):
    """Fit the correspondence between the source and target reference meshes from the markers"""
    bl_idname = "deformation_transfer.fit"
    bl_label = "Fit Correspondence"

    def make_job(self, context):
        return pipeline.fit_job(context.scene, context.view_layer)

    def done_message(self, result):
        corr = result["correspondence"]
        return f"Correspondence: {len(corr.pairs)} triangle pairs ({pipeline.format_stats(corr.stats)})"

    def warnings(self, context, result):
        """Issue 12: markers that disagree with any rotation and scale; a gap map not written."""
        from ..correspondence.orientation import RESIDUAL_WARNING
        out = []
        res = result["correspondence"].stats.get("marker_residual_relative")
        if isinstance(res, float) and res > RESIDUAL_WARNING:
            out.append(f"The markers disagree with any rotation and scale by {100 * res:.1f} % of the "
                       "size: the reference poses may differ in stance, or markers are misplaced")
        skipped = result.get("gap_map_skipped") or []
        if skipped:  # never overwrite an attribute the add-on did not make
            out.append(f"Gap map not written on {', '.join(skipped)}: it has its own "
                       "'DT Fit Gaps' attribute")
        return out


class DT_OT_identity(JobOperator, bpy.types.Operator):
    """Use the identity correspondence (source and target have the same vertices and faces)"""
    bl_idname = "deformation_transfer.identity_correspondence"
    bl_label = "Identity Correspondence"

    def make_job(self, context):
        return pipeline.identity_job(context.scene, context.view_layer)

    def done_message(self, result):
        return f"Identity correspondence: {len(result['correspondence'].pairs)} pairs"


class DT_OT_transfer(JobOperator, bpy.types.Operator):
    """Transfer the source's deformation over the frame range onto the target"""
    bl_idname = "deformation_transfer.transfer"
    bl_label = "Transfer"

    def make_job(self, context):
        from ..blender import setups  # source kind: animation (pipeline) or named shape keys
        return setups.transfer_job_for_active(context.scene, context.view_layer, bpy.data.filepath)

    def warnings(self, context, result):
        if result.get("shape_keys"):
            from ..blender import shapekey_transfer
            return shapekey_transfer.warnings(result)
        tgt = context.scene.deformation_transfer.target
        why = pointcache.deformer_warning(tgt) if tgt is not None else ""
        return list(result.get("warnings", [])) + ([why] if why else [])

    def done_message(self, result):
        if result.get("shape_keys"):
            from ..blender import shapekey_transfer
            return shapekey_transfer.done_message(result)
        t = result["timings"]
        where = f" to {result['path']}" if result.get("path") else ""
        return (f"Transferred {t['frames']} frames{where} (read {t['read_s']:.2f} s, "
                f"factor {t['factor_s']:.2f} s, solve {t['solve_s']:.2f} s, write {t['write_s']:.2f} s)")


class DT_OT_clear_correspondence(bpy.types.Operator):
    """Forget the stored correspondence"""
    bl_idname = "deformation_transfer.clear_correspondence"
    bl_label = "Clear Correspondence"
    bl_options = {'REGISTER', 'UNDO'}

    @classmethod
    def poll(cls, context):
        return polls.any_correspondence(cls, context)

    def execute(self, context):
        from ..blender import storage
        storage.clear(context.scene)
        s = context.scene.deformation_transfer
        s.fit_stats = ""
        s.fit_regions = ""  # issue 12: the worst regions and gap maps of that fit
        from ..blender import colors
        for obj in (s.source, s.target):
            if obj is not None and obj.type == 'MESH':
                colors.remove_gap_colors(obj)
        return {'FINISHED'}


classes = (DT_OT_fit, DT_OT_identity, DT_OT_transfer, DT_OT_clear_correspondence)

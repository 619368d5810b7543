"""Panel draw() without a window, for the Blender-layer tests: a recording layout and a checker
that every property, operator and list a panel names exists (not a test module itself)."""


class RecordingLayout:
    """Records prop()/operator()/template_list()/label() calls as ``(kind, args, kwargs)`` in
    ``log``; every other layout call returns another recorder."""

    def __init__(self, log):
        object.__setattr__(self, "log", log)

    def __getattr__(self, name):
        if name in ("prop", "operator", "template_list", "label"):
            def call(*args, **kw):
                self.log.append((name, args, kw))
                return type("Props", (), {})()  # operator() properties: settable
            return call
        return lambda *a, **k: RecordingLayout(self.log)

    def __setattr__(self, name, value):
        object.__setattr__(self, name, value)


def draw_panel(cls, context, methods=("draw",)):
    """Run ``cls.<method>(panel, context)`` for each of ``methods`` against a recording layout;
    asserts that every named property, operator and template list exists. Returns the log."""
    import bpy
    log = []
    fake = type("P", (), {"layout": RecordingLayout(log)})()
    for method in methods:
        getattr(cls, method)(fake, context)
    for kind, args, kw in log:
        if kind == "prop":
            assert args[1] in args[0].bl_rna.properties, args[1]
        elif kind == "operator":
            mod, op = args[0].split(".")
            assert getattr(getattr(bpy.ops, mod), op).get_rna_type() is not None, args[0]
        elif kind == "template_list":
            assert args[3] in args[2].bl_rna.properties and args[5] in args[4].bl_rna.properties, args
    return log

"""``blender --command deformation_transfer ...``: the command line inside a (background) Blender.
:mod:`.commands` registers the command and runs the subcommands; :mod:`.shapekeys` the
``transfer --shape-keys`` mode; both name themselves ``PROG`` and share ``add_output_arguments``.
bpy is imported inside functions only."""

COMMAND_ID = "deformation_transfer"
PROG = "blender --command deformation_transfer"   # the program name in usage and error lines


def add_output_arguments(p):
    """--save, --json, --json-out and -q: what every headless command writes and prints."""
    p.add_argument("--save", action="store_true", help="save the .blend with the results")
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    p.add_argument("--json-out", metavar="FILE", default=None,
                   help="write that JSON object to FILE (atomically): parse this, not stdout, "
                        "where Blender prints its own lines")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress on stderr")

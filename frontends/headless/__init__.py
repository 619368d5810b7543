"""``blender --command deformation_transfer ...``: the command line inside a (background) Blender.
:mod:`.commands` registers the command and runs the subcommands; :mod:`.shapekeys` the
``transfer --shape-keys`` mode.  bpy is imported inside functions only."""

"""Front ends of deformation_transfer: the OBJ command line (:mod:`.cli`, with the ``edit``
subcommand in :mod:`.edit`), the headless ``blender --command deformation_transfer`` commands
(:mod:`.headless`) and the demo (:mod:`.demo`).  They call the core (solver, correspondence,
editing, fileio) and, for the headless commands and the demo's .blend, the Blender layer; the core
never imports them."""

"""The demo: procedural horse -> camel transfer of a walk, an edit propagated, ``demo.blend``
and a contact sheet ``demo.png`` (see :mod:`.pipeline`; command: ``deformation-transfer demo``)."""
from .pipeline import SIZES, DemoResult, run_demo

__all__ = ["SIZES", "DemoResult", "run_demo"]

"""kneeflow: a reproducible, subject-specific knee-mechanics workflow.

Stages (each a subpackage with a plain-function core and a thin CLI):
``demo`` (synthetic subject), ``imaging`` (volumes, phantom CT), ``segment``
(segmentation, meshing, implant placement, landmarks).
"""

__version__ = "0.1.0"

"""The demo subject: a seeded, synthetic right knee after total knee replacement.

A parametric adult right knee (femur, tibia, patella, fibula) is built from smooth
primitives with manifold3d booleans (:mod:`.anatomy`), resected and implanted with a
femoral component, tibial tray, insert and patellar button, each in its own CAD frame and
placed by a 4x4 pose (:mod:`.implants`); a CT-like volume is synthesised from it with
:mod:`kneeflow.imaging.phantom` (:mod:`.generate`). Units are SI (metres) throughout; the
world frame is RAS+ (x towards the subject's right, which is lateral for this right knee,
y anterior, z superior), knee in full extension, the joint line at z = 0.

Two entry points:

- :func:`build_demo_knee` (pure): ``DemoKneeParameters`` and a seed in, a :class:`DemoKnee`
  out (bones and placed-component geometry, CAD meshes, poses, CT envelope, landmarks);
  the same seed gives identical meshes, another seed another (realistic) subject.
- :func:`generate_demo_subject`: writes the subject folder::

      <out_dir>/ct.nii.gz                      CT-like volume, int16 HU, 0.5 mm, oblique grid
      <out_dir>/cad/<component>.stl            implant CAD meshes in their CAD frames (m)
      <out_dir>/truth/<bone>.stl               femur, tibia, patella, fibula (world, m)
      <out_dir>/truth/<component>.stl          placed components (world, m)
      <out_dir>/truth/poses.json               CAD -> world 4x4 per component
      <out_dir>/truth/parameters.json          nominal and realised parameters, seed, gaps
      <out_dir>/truth/landmarks.json           reference landmarks (condyle centres, ...)
      <out_dir>/subject.json                   id, side, mass, height, image, cad, materials

Later stages add motion trials to this subject as ``<out_dir>/trials/<trial>/`` (markers,
ground reactions, measured kinematics). Because :func:`build_demo_knee` is pure and returns
the full geometry, poses and landmarks, a trial generator can rebuild the same knee from the
seed in ``truth/parameters.json`` (or read ``truth/``) without re-running the CT, and
:func:`generate_demo_subject` leaves any existing ``trials/`` folder in place.
"""

from .anatomy import DemoKneeParameters
from .generate import (BONES, COMPONENT_MATERIALS, COMPONENT_PARENTS, COMPONENTS, DemoKnee, build_demo_knee,
                       generate_demo_subject)

__all__ = ["DemoKneeParameters", "DemoKnee", "build_demo_knee", "generate_demo_subject", "BONES",
           "COMPONENTS", "COMPONENT_MATERIALS", "COMPONENT_PARENTS"]

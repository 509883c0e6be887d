"""Synthetic test bench: physically faithful renders of ground, stereo and contact-patch cameras.

No public footage with ground truth exists, so every accuracy test and the demo run on this
simulator. Modules:

* :mod:`dicvd.sim.camera` -- ``Camera`` (OpenCV intrinsics + distortion), ``Pose``, ``StereoRig``.
* :mod:`dicvd.sim.textures` -- seeded world-space procedural textures (asphalt, concrete,
  speckle, Belgian paving, tyre tread), evaluable at arbitrary float (x, y) in mm.
* :mod:`dicvd.sim.heightfield` -- road height fields h(x, y) (flat, sinusoid, Belgian paving,
  ISO 8608 random roads) and PSD / ISO 8608 classification helpers.
* :mod:`dicvd.sim.ground` -- ground-camera renderer (plane or height field, any 6-DoF pose,
  supersampling, motion blur, noise, illumination), mono and stereo.
* :mod:`dicvd.sim.contact_patch` -- rolling-tyre contact-patch renderer with slip-ratio truth.

Motion models and reference sensors live in :mod:`dicvd.sim.motion` / :mod:`dicvd.sim.sensors`,
calibration targets in :mod:`dicvd.sim.targets`.
"""

from dicvd.sim.camera import Camera, Pose, StereoRig

__all__ = ["Camera", "Pose", "StereoRig"]

"""The digital twin of the rig: task-board scenes and checkerboard pairs, rendered and sensed.

It stands in for the paper's cameras (``docs/twin.md``): :mod:`~rgbdman.twin.rig` (the two
sensors and their frames), :mod:`~rgbdman.twin.parts` (the nine parts' meshes and materials),
:mod:`~rgbdman.twin.render` (the renderers), :mod:`~rgbdman.twin.depth_sensor` (the depth
sensor's noise model), :mod:`~rgbdman.twin.checkerboard` (calibration pairs) and
:mod:`~rgbdman.twin.synth` (a capture folder of scenes, ``rgbdman synth``). The twin's heavy
dependencies (trimesh, pybullet, Mitsuba) are imported only inside this package; the pipeline
(``rgbdman.capture`` ... ``rgbdman.training``) never imports it.
"""

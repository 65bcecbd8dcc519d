"""The digital twin of the rig: task-board scenes (or a user's own cell) and checkerboard pairs, rendered and sensed.

It stands in for the paper's cameras (``docs/twin.md``): :mod:`~rgbdman.twin.rig` (the two
sensors and their frames, a user's rig from its calibration), :mod:`~rgbdman.twin.parts` (the
parts file: meshes or shapes, materials, counts, rest poses; the nine parts of the paper by
default), :mod:`~rgbdman.twin.meshes` (mesh files read and checked, simplified, stable poses),
:mod:`~rgbdman.twin.render` (the renderers), :mod:`~rgbdman.twin.depth_sensor` (the depth
sensors' noise models), :mod:`~rgbdman.twin.physics` (dropped parts settled),
:mod:`~rgbdman.twin.randomize` (domain randomisation), :mod:`~rgbdman.twin.checkerboard`
(calibration pairs) and :mod:`~rgbdman.twin.synth` (a capture folder of scenes, ``rgbdman synth``), made
by :mod:`~rgbdman.twin.runner` (the run over the scenes), :mod:`~rgbdman.twin.shots` (one scene rendered,
sensed and written), :mod:`~rgbdman.twin.scenes` (what a scene holds), :mod:`~rgbdman.twin.layout` (where
its things go), :mod:`~rgbdman.twin.truth` (labels and truth files) and :mod:`~rgbdman.twin.realism` (the
realism report).
The twin's heavy dependencies (trimesh, pybullet, Mitsuba) are imported only inside this package;
the pipeline (``rgbdman.capture`` ... ``rgbdman.training``) never imports it.
"""

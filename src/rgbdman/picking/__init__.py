"""Simulated picking: does a detection let a Franka Panda pick the part? (``rgbdman pick-eval``, docs/picking.md)

* :mod:`rgbdman.picking.cell`: the pybullet cell (twin scene + Panda), its settings and one pick's outcome;
* :mod:`rgbdman.picking.motion`: inverse kinematics and the simulated approach, descent, close and lift;
* :mod:`rgbdman.picking.grasp`: a top-down grasp from a detection's depth points (no simulator);
* :mod:`rgbdman.picking.evaluate`: matching, causes of failure, the summary;
* :mod:`rgbdman.picking.run`: the loop over a capture's scenes (:func:`pick_eval`);
* :mod:`rgbdman.picking.report`: ``pick_report.md``;
* :mod:`rgbdman.picking.command`: the ``pick-eval`` command's flags and handler (:func:`add_pick_eval_command`).

Importing this package is cheap: pybullet, torch and the twin load when a pick runs.
"""

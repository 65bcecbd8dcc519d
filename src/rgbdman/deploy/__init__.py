"""Using a trained detector: the Predictor and what is built on it (the optional extras onnx, serve, basler, realsense).

:mod:`~rgbdman.deploy.predictor` (``Predictor``: image + cloud or depth -> detections with 3D
positions; ``PredictorMetadata``), :mod:`~rgbdman.deploy.positions` (the 3D-position geometry:
metres, camera and robot frames), :mod:`~rgbdman.deploy.detect` (``rgbdman detect``: folders
of frames -> ``detections.json`` and overlays), :mod:`~rgbdman.deploy.export` (ONNX export and
its parity check), :mod:`~rgbdman.deploy.service` (the HTTP service, FastAPI) and
:mod:`~rgbdman.deploy.sensors` (Basler and RealSense sources for ``rgbdman capture``). The
pipeline never imports this package; it imports the pipeline.
"""

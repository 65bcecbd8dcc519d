"""The twin's bytes depend on the seed alone: not on the number of workers, their timing, or what ran before."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest

from rgbdman.twin.scenes import sample_scene
from rgbdman.twin.synth import synthesize


def _digests(root: Path) -> dict[str, str]:
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


@pytest.mark.slow
def test_one_and_two_workers_give_identical_files_and_a_background_per_scene(tmp_path: Path) -> None:
    one = synthesize(tmp_path / "w1", scenes=6, seed=5, calibration_pairs=2, workers=1, progress=False)
    two = synthesize(tmp_path / "w2", scenes=6, seed=5, calibration_pairs=2, workers=2, progress=False)
    a, b = _digests(one), _digests(two)
    assert len(a) > 30 and a == b, [k for k in a if a[k] != b.get(k)][:5]
    report = json.loads((one / "synth_report.json").read_text())
    assert report["distinct_backgrounds"] == report["scenes"] == 6
    # a second synth in the same process (the renderer's texture cache warm) gives the same bytes again
    again = synthesize(tmp_path / "again", scenes=6, seed=5, calibration_pairs=2, workers=1, progress=False)
    assert _digests(again) == a


def test_each_scene_draws_its_own_table_and_board_texture() -> None:
    scenes = [sample_scene(i, 0, ["hex_nut"])[0] for i in range(4)]
    for key in ("table", "board"):
        textures = [s.textures[key] for s in scenes]
        assert all(not np.array_equal(textures[0], t) for t in textures[1:]), key


def test_a_scene_renders_the_same_whatever_was_rendered_before() -> None:
    """pybullet caches textures by file name per process: a scene rendered after another must not get its texture."""
    from rgbdman.twin.render import TinyRenderer
    from rgbdman.twin.rig import default_rig

    rig = default_rig("cpu")
    T = np.linalg.inv(rig.T_world_from_cam)
    a, b = (sample_scene(i, 1, ["hex_nut"])[0] for i in (0, 1))
    fresh = TinyRenderer().render(b, rig.camera, T).rgb
    warm = TinyRenderer()
    warm.render(a, rig.camera, T)
    assert np.array_equal(warm.render(b, rig.camera, T).rgb, fresh)

"""``rgbdman synth --ray``: each scene a Ray task, on a local Ray instance of 2 worker processes.

The files must be those of ``--workers 1``, byte for byte (each scene is a function of
``(seed, index)``), and a re-run must make only the scenes whose files are missing.
"""

from __future__ import annotations

import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from rgbdman.errors import ConfigError, DataError
from rgbdman.twin.synth import synthesize

#: the smallest twin synth makes: a few scenes of the cpu size (640x400), no checkerboard pairs
TINY: dict[str, Any] = {"scenes": 4, "seed": 5, "calibration_pairs": 0, "size": "cpu", "progress": False}
#: the files of one scene (its stem's)
SCENE_FILES = (
    "images/{}.png",
    "clouds/{}.npy",
    "truth/masks/{}.png",
    "truth/depth_masks/{}.png",
    "truth/scenes/{}.json",
)


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_without_ray_the_cli_says_what_to_install_in_one_line_and_writes_nothing(
    tmp_path: Path, monkeypatch, capsys
) -> None:
    from rgbdman.cli import main

    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` raises ImportError
    out = tmp_path / "twin"
    assert main(["synth", str(out), "--scenes", "1", "--calibration-pairs", "0", "--quiet", "--ray"]) == 2
    err = capsys.readouterr().err.strip()
    assert "--ray needs Ray" in err and "pip install ray" in err and len(err.splitlines()) == 1
    assert not out.exists()
    with pytest.raises(ConfigError, match="pip install ray"):  # the API says the same
        synthesize(tmp_path / "api", **TINY, ray="local")


@pytest.fixture(scope="module")
def local_ray() -> Iterator[Any]:
    """A local Ray instance of 2 CPUs (2 worker processes) for this module's tests; they skip without one."""
    ray = pytest.importorskip("ray", reason="synth --ray needs Ray (pip install ray)")
    try:
        ray.init(address="local", num_cpus=2, include_dashboard=False, object_store_memory=80 * 2**20)
    except Exception as e:  # no room for Ray's processes, shared memory refused, ...
        pytest.skip(f"a local Ray instance cannot start here: {' '.join(str(e).split())[:200]}")
    try:
        yield ray
    finally:
        ray.shutdown()


@pytest.mark.slow
def test_ray_tasks_write_the_files_of_one_worker_and_a_rerun_makes_only_the_missing_scene(
    tmp_path: Path, local_ray: Any
) -> None:
    one = synthesize(tmp_path / "one", **TINY, workers=1)
    expected = _files(one)
    assert sum(name.startswith("images/") for name in expected) == TINY["scenes"]
    assert local_ray.cluster_resources()["CPU"] == 2  # two scenes at once, in two worker processes
    twin = synthesize(tmp_path / "ray", **TINY, ray="local")  # the Ray already started is used
    assert _files(twin) == expected
    # a stopped run: one scene's files gone (its truth among them); the re-run, through the CLI,
    # makes that scene again, the same bytes, and leaves the other scenes' files as they were
    gone = [f.format("scene_0002") for f in SCENE_FILES]
    for name in gone:
        (twin / name).unlink()
    kept = {
        name: ((twin / name).stat().st_ino, (twin / name).stat().st_mtime_ns)
        for name in expected
        if name.split("/")[-1].startswith("scene_") and name not in gone
    }
    assert len(kept) == len(SCENE_FILES) * (TINY["scenes"] - 1)
    from rgbdman.cli import main

    cmd = ["synth", str(twin), "--scenes", "4", "--seed", "5", "--calibration-pairs", "0", "--quiet"]
    assert main([*cmd, "--ray", "local"]) == 0
    assert _files(twin) == expected
    assert {name: ((twin / name).stat().st_ino, (twin / name).stat().st_mtime_ns) for name in kept} == kept


@pytest.mark.slow
def test_a_scene_that_fails_in_its_task_stops_the_run_with_its_own_one_line_error(
    tmp_path: Path, local_ray: Any, monkeypatch
) -> None:
    import dataclasses

    import cv2
    import numpy as np

    import rgbdman.twin.synth as synth

    folder = tmp_path / "textures"
    folder.mkdir()
    cv2.imwrite(str(folder / "wood.png"), np.full((64, 64, 3), 120, np.uint8))
    checked = synth.load_texture_pool

    def changed_since(path: Any) -> Any:  # the driver's digest no longer the file's: each task refuses it
        pool = checked(path)
        return dataclasses.replace(pool, digests=tuple("0" * 64 for _ in pool.digests))

    monkeypatch.setattr(synth, "load_texture_pool", changed_since)
    with pytest.raises(DataError, match=r"wood\.png: changed while the twin was being made") as caught:
        synthesize(tmp_path / "twin", **TINY, textures=folder, ray="local")
    assert caught.value.path == folder / "wood.png"
    assert "\n" not in str(caught.value)

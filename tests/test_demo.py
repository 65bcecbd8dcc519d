from __future__ import annotations

from pathlib import Path

import pytest

from rgbdman.cli import main


@pytest.mark.slow
def test_demo_end_to_end_quick(tmp_path: Path, capsys) -> None:
    out = tmp_path / "demo"
    assert main(["demo", "--quick", "--out", str(out)]) == 0
    printed = capsys.readouterr()
    assert "report:" in printed.out
    for stage in ("[1/5", "[2/5", "[3/5", "[4/5", "[5/5"):
        assert stage in printed.err
    # calibrated from the checkerboard pairs, not copied from the truth
    assert (out / "capture" / "calibration_report.md").is_file()
    assert (out / "capture" / "calibration.json").read_bytes() != (
        out / "capture" / "truth" / "calibration.json"
    ).read_bytes()
    report = (out / "experiment" / "report.md").read_text()
    for label in ("| RGB |", "| Depth |", "| RGB-D |"):
        assert label in report
    for png in ("results_chart.png", "training_curves.png", "qualitative.png"):
        assert (out / "experiment" / png).is_file()
    assert len((out / "experiment" / "results.jsonl").read_text().splitlines()) == 6


def test_demo_trains_the_papers_three_rows_by_default() -> None:
    from rgbdman.demo import DemoConfig

    assert DemoConfig().modalities == ("rgb", "depth", "rgbd")
    assert DemoConfig().parallel == 2


def test_demo_refuses_an_unknown_modality_before_writing_anything(tmp_path: Path, capsys) -> None:
    out = tmp_path / "demo"
    assert main(["demo", "--modalities", "rgb,thermal", "--out", str(out)]) == 2
    assert "rgb,thermal" in capsys.readouterr().err
    assert not out.exists()

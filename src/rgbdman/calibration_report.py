"""The calibration's outputs: ``calibration_report.{md,json}``, the overlay pictures, the summary.

:func:`write_outputs` writes, beside ``calibration.json`` (written last: its presence means
success), ``calibration_report.json`` (:meth:`CalibrationResult.to_dict`),
``calibration_report.md`` (:func:`report_markdown`, a reading of that JSON) and
``calibration_overlays/`` (:func:`overlay` per kept pair, and ``summary.png``).
:func:`summary_lines` are what ``rgbdman calibrate`` prints.

The solver (:mod:`rgbdman.calibration`) does not know this module: the report reads its result.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from rgbdman.calibration import Board, CalibrationResult, Pair, board_in_camera
from rgbdman.capture import Calibration, read_cloud
from rgbdman.files import PathLike
from rgbdman.projection import project_points


def write_outputs(result: CalibrationResult, out_path: PathLike) -> list[Path]:
    """Write ``calibration.json`` (``out_path``), ``calibration_report.{md,json}`` and the overlay PNGs beside it.

    ``result`` is :func:`rgbdman.calibration.calibrate`'s. Returns the files written,
    ``calibration.json`` last.

    The overlays (``calibration_overlays/<stem>.png``, one per kept pair, and
    ``summary.png``) show the cloud projected into the image, coloured by depth,
    the plate's outline from the image (green) and from the cloud (magenta).
    """
    kept = result.extrinsics.kept_pairs if result.extrinsics is not None else {}
    shots = [(s, result.images[s], result.clouds[s], kept[s]) for s in sorted(kept)]
    return _write(result.calibration, result.to_dict(), shots, Path(out_path), result.board)


def _write(
    cal: Calibration,
    report: Mapping[str, Any],
    shots: list[tuple[str, Path, Path, Pair]],
    out: Path,
    board: Board,
) -> list[Path]:
    """The files of :func:`write_outputs`; ``shots``: ``(stem, image, cloud, pair)`` of each kept pair."""
    from rgbdman.capture import save_calibration
    from rgbdman.files import atomic_write_bytes, atomic_write_json, write_png

    folder = out.parent
    overlay_dir = folder / "calibration_overlays"
    written = []
    thumbs = []
    for stem, image_path, cloud_path, pair in shots:
        img = overlay(cal, image_path, cloud_path, pair, board)
        write_png(overlay_dir / f"{stem}.png", img)
        written.append(overlay_dir / f"{stem}.png")
        thumbs.append((stem, img))
    if thumbs:
        write_png(overlay_dir / "summary.png", _mosaic(thumbs, report))
        written.append(overlay_dir / "summary.png")
    atomic_write_json(folder / "calibration_report.json", report)
    atomic_write_bytes(folder / "calibration_report.md", report_markdown(report).encode())
    save_calibration(cal, out)  # last: its presence means success
    return [*written, folder / "calibration_report.json", folder / "calibration_report.md", out]


def summary_lines(result: CalibrationResult) -> list[str]:
    """What ``rgbdman calibrate`` prints about a result: the intrinsics' RMS (when estimated), the pairs, the errors."""
    lines = []
    if result.intrinsics is not None:
        lines.append(
            f"intrinsics: RMS {result.intrinsics.rms_px:.3f} px; board not found in "
            f"{len(result.board_not_found_in_images)} of {len(result.images)} images"
        )
    ext = result.extrinsics
    if ext is None:
        lines.append(f"extrinsics: not estimated ({result.extrinsics_skipped})")
        return lines
    worst = ext.largest_errors
    lines.append(
        f"extrinsics: {len(ext.kept)} pairs kept of {ext.pairs} ({len(ext.rejected)} rejected, "
        f"{len(ext.removed)} removed); largest errors {1000 * worst.translation_m:.2f} mm, "
        f"{worst.rotation_deg:.3f} deg"
    )
    return lines


def overlay(cal: Calibration, image_path: Path, cloud_path: Path, pair: Pair, board: Board) -> NDArray[np.uint8]:
    """The image with the cloud projected through the calibration (colour = depth) and the board outlines."""
    from rgbdman.files import read_rgb
    from rgbdman.projection import depth_map_from_points

    rgb = read_rgb(image_path)
    pts, _ = read_cloud(cloud_path)
    depth = depth_map_from_points(pts, cal.camera, cal.T_cam_from_depth)
    valid = depth > 0
    out = (0.6 * rgb).astype(np.uint8)
    if valid.any():
        lo, hi = np.percentile(depth[valid], [2, 98])
        norm = np.clip((depth - lo) / max(hi - lo, 1e-6) * 255, 0, 255).astype(np.uint8)
        colour = cv2.cvtColor(cv2.applyColorMap(norm, cv2.COLORMAP_TURBO), cv2.COLOR_BGR2RGB)
        grown = cv2.dilate(valid.astype(np.uint8), np.ones((2, 2), np.uint8)) > 0
        colour = cv2.dilate(colour, np.ones((2, 2), np.uint8))
        out[grown] = colour[grown]
    _, _, corners_c = board_in_camera(pair, board)
    T = cal.T_cam_from_depth
    corners_l = pair.cloud_board.corners @ T[:3, :3].T + T[:3, 3]
    thick = max(1, round(rgb.shape[1] / 640))
    for pts3, col in ((corners_c, (0, 255, 0)), (corners_l, (255, 0, 255))):
        uv, _, _ = project_points(cal.camera, pts3)
        cv2.polylines(out, [np.round(uv).astype(np.int32).reshape(-1, 1, 2)], True, col, thick, cv2.LINE_AA)
    return out


def _mosaic(thumbs: list[tuple[str, NDArray[np.uint8]]], report: Mapping[str, Any], cols: int = 4) -> NDArray[np.uint8]:
    tw = 400
    tiles = []
    errs = report.get("extrinsics", {}).get("errors", {})
    for stem, img in thumbs[:16]:
        h, w = img.shape[:2]
        t = cv2.resize(img, (tw, round(h * tw / w)), interpolation=cv2.INTER_AREA)
        e = errs.get(stem)
        label = stem if e is None else f"{stem}  {e['translation_m'] * 1000:.1f} mm  {e['rotation_deg']:.2f} deg"
        cv2.rectangle(t, (0, 0), (tw, 22), (0, 0, 0), -1)
        cv2.putText(t, label, (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
        tiles.append(t)
    while len(tiles) % cols:
        tiles.append(np.zeros_like(tiles[0]))
    rows = [np.hstack(tiles[i : i + cols]) for i in range(0, len(tiles), cols)]
    return np.vstack(rows)


def report_markdown(report: Mapping[str, Any]) -> str:
    """``calibration_report.md``: what a person checks after calibrating.

    ``report`` is ``calibration_report.json``'s content (:meth:`CalibrationResult.to_dict`), so
    the page can be rebuilt from the saved file.
    """
    lines = ["# Calibration report", "", "## Camera intrinsics", "", *_intrinsics_lines(report)]
    lines += ["", "## Extrinsics: T_cam_from_depth", "", *_extrinsics_lines(report["extrinsics"])]
    return "\n".join(lines) + "\n"


def _intrinsics_lines(report: Mapping[str, Any]) -> list[str]:
    """The report's intrinsics section: the camera, its RMS, the images it could not use."""
    intr = report["intrinsics"]
    K = np.array(intr["K"])
    lines = [
        f"- model: {intr['model']}; fx {K[0, 0]:.2f}, fy {K[1, 1]:.2f}, cx {K[0, 2]:.2f}, cy {K[1, 2]:.2f} px; "
        f"dist {[round(v, 5) for v in intr['dist']]}"
    ]
    if intr.get("estimated"):
        lines.append(f"- RMS reprojection error: {intr['rms_px']:.3f} px over {len(intr['per_image_rms_px'])} images")
        worst = sorted(intr["per_image_rms_px"].items(), key=lambda kv: -kv[1])[:5]
        lines.append("- worst images: " + ", ".join(f"{s} {v:.3f} px" for s, v in worst))
        if intr.get("outliers_left_out"):
            lines.append(
                "- left out of the intrinsics (RMS over 3x the median): "
                + ", ".join(f"{s} {v:.2f} px" for s, v in intr["outliers_left_out"].items())
            )
    else:
        lines.append("- given (--intrinsics), not estimated")
    if report["board_not_found_in_images"]:
        lines.append(f"- board not found in: {', '.join(report['board_not_found_in_images'])}")
    for key, what in (
        ("images_without_cloud", "images without a cloud"),
        ("clouds_without_image", "clouds without an image"),
    ):
        if report[key]:
            lines.append(f"- {what} (stems do not match): {', '.join(report[key])}")
    return lines


def _extrinsics_lines(ext: Mapping[str, Any]) -> list[str]:
    """The report's extrinsics section: ``T``, the pairs, their errors (``ext``: the JSON's ``extrinsics``)."""
    if not ext["estimated"]:
        return [f"not estimated: {ext['why']}"]
    T = np.array(ext["T_cam_from_depth"])
    rpy = Rotation.from_matrix(T[:3, :3]).as_euler("xyz", degrees=True)
    lines = [
        f"- translation (m): {T[0, 3]:.4f}, {T[1, 3]:.4f}, {T[2, 3]:.4f}; rotation (xyz Euler, deg): "
        f"{rpy[0]:.2f}, {rpy[1]:.2f}, {rpy[2]:.2f}"
    ]
    lim = ext["limits"]
    lines.append(
        f"- pairs: {ext['pairs']} found, {ext['usable']} usable, {len(ext['removed'])} removed, "
        f"{len(ext['kept'])} kept; limits {lim['max_translation_m'] * 1000:.1f} mm / {lim['max_rotation_deg']:.1f} deg "
        f"{'met' if ext['limits_met'] else 'NOT met (stopped at the minimum number of pairs)'}"
    )
    errs = ext["errors"]
    lines.append(
        "- largest kept errors: translation {:.2f} mm, rotation {:.3f} deg, reprojection {:.2f} px".format(
            1000 * max(e["translation_m"] for e in errs.values()),
            max(e["rotation_deg"] for e in errs.values()),
            max(e["reprojection_px"] for e in errs.values()),
        )
    )
    if ext["rejected"]:
        lines += ["", "### Rejected pairs", ""] + [f"- {r['stem']}: {r['why']}" for r in ext["rejected"]]
    if ext["removed"]:
        lines += ["", "### Removed pairs (worst first)", ""] + [f"- {r['stem']}: {r['why']}" for r in ext["removed"]]
    lines += [
        "",
        "### Kept pairs",
        "",
        "| pair | translation (mm) | rotation (deg) | reprojection (px) |",
        "| --- | --- | --- | --- |",
    ]
    for s in sorted(errs):
        e = errs[s]
        lines.append(
            f"| {s} | {e['translation_m'] * 1000:.2f} | {e['rotation_deg']:.3f} | {e['reprojection_px']:.2f} |"
        )
    lines += [
        "",
        "Overlays: `calibration_overlays/` (cloud coloured by depth; plate outline from the image in green, "
        "from the cloud in magenta).",
    ]
    return lines

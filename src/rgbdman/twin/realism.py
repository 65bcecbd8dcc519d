"""The realism report of a twin (``OUT/synth_report.json``, ``rgbdman synth --report``): per class the RGB
contrast, the depth returns and the box sizes, and the depth error on the support, measured from the files.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray
from tqdm import tqdm

from rgbdman.depth_encoding import depth_mm_to_metres
from rgbdman.errors import DataError
from rgbdman.files import atomic_write_json, read_json, read_png_unchanged, read_rgb
from rgbdman.projection import pixel_rays
from rgbdman.twin.layout import BOARD_DIMS_M, BOARD_INSTANCE
from rgbdman.twin.rig import Rig, rig_from_truth
from rgbdman.twin.truth import placement_counts


def synth_report(out_dir: str | os.PathLike[str], *, progress: bool = True) -> dict[str, Any]:
    """Measure a twin capture and write ``OUT/synth_report.json``.

    Per class, over all its labelled instances:

    * ``rgb_contrast``: distance between the mean RGB of the part's visible pixels
      and that of a 6-px ring of non-part pixels around it, divided by
      ``255 * sqrt(3)`` (0 = invisible against its background, 1 = black on white);
    * ``depth_return_fraction``: the share of the part's pixels in the depth
      sensor's own image that have a return in the cloud;
    * ``box_px``: mean box width, height and ``sqrt(w * h)`` in camera pixels.

    ``distinct_backgrounds``: how many different (table, board) texture pairs the scenes drew
    (``textures`` of ``truth/scenes/<stem>.json``; every scene draws its own).

    And ``depth_rms_board_m``: RMS of cloud z minus the true z on the board's top
    face (away from its edges and the parts), with the board's mean distance and
    the model's expected sigma there. A table scene measures the table, a bin scene the bin's floor.
    """
    out = Path(out_dir)
    settings = read_json(out / "truth" / "synth_settings.json")
    rig = rig_from_truth(out)
    Kd = np.asarray(read_json(out / "truth" / "rig.json")["depth_camera"]["K"])
    stems = sorted(p.stem for p in (out / "truth" / "scenes").glob("*.json"))
    if not stems:
        raise DataError(out, "holds no twin scenes (truth/scenes/ is empty)")
    names = [c["name"] for c in read_json(out / "annotations.json")["categories"] if c["id"] != 0]
    acc: dict[str, dict[str, list[float]]] = {n: {"contrast": [], "ret": [], "w": [], "h": []} for n in names}
    board_err: list[NDArray[np.float32]] = []
    board_z: list[float] = []
    backgrounds: set[tuple[str, ...]] = set()
    kernel = np.ones((13, 13), np.uint8)
    drawn, left_out = placement_counts(out, stems)
    for stem in tqdm(stems, desc="report", unit="scene", disable=not progress):
        truth = read_json(out / "truth" / "scenes" / f"{stem}.json")
        textures = truth.get("textures") or {}
        frame = (truth.get("background") or {}).get("frame")  # a real frame (--backgrounds), or None
        backgrounds.add((*(str(textures.get(k)) for k in ("table", "board")), str(frame)))
        rgb = read_rgb(out / "images" / f"{stem}.png").astype(np.float64)
        mask = read_png_unchanged(out / "truth" / "masks" / f"{stem}.png")
        dmask = read_png_unchanged(out / "truth" / "depth_masks" / f"{stem}.png")
        col, row, z_meas = _returns(out, stem, rig, Kd, dmask.shape)
        returned = np.zeros(dmask.shape, bool)
        returned[row, col] = True
        parts_px = (mask > 0) & (mask != BOARD_INSTANCE)
        for lab in truth["labels"]:
            inst = lab["instance_id"]
            m = mask == inst
            ring = (cv2.dilate(m.astype(np.uint8), kernel) > 0) & ~m & ~parts_px
            if ring.sum() >= 10:
                diff = rgb[m].mean(0) - rgb[ring].mean(0)
                acc[lab["category"]]["contrast"].append(float(np.linalg.norm(diff) / (255 * np.sqrt(3))))
            dm = dmask == inst
            if dm.sum() >= 3:
                acc[lab["category"]]["ret"].append(float(returned[dm].mean()))
            acc[lab["category"]]["w"].append(lab["bbox"][2])
            acc[lab["category"]]["h"].append(lab["bbox"][3])
        found = _support_depth_error(truth, rig, Kd, dmask, col, row, z_meas, kernel)
        if found is not None:
            board_err.append(found[0])
            board_z.append(found[1])
    per_class = {}
    for name, a in acc.items():
        w, h = np.array(a["w"]), np.array(a["h"])
        per_class[name] = {
            "instances": len(a["w"]),
            "drawn": drawn.get(name, 0),
            "not_placed": left_out.get(name, 0),
            "rgb_contrast": float(np.mean(a["contrast"])) if a["contrast"] else None,
            "depth_return_fraction": float(np.mean(a["ret"])) if a["ret"] else None,
            "box_px": {"w": float(w.mean()), "h": float(h.mean()), "sqrt_area": float(np.sqrt(w * h).mean())}
            if w.size
            else None,
        }
    err = np.concatenate(board_err) if board_err else np.zeros(0)
    z_mean = float(np.mean(board_z)) if board_z else float("nan")
    report = {
        "scenes": len(stems),
        "settings": settings,
        "distinct_backgrounds": len(backgrounds),
        # parts drawn for a scene that found no room in it (truth/scenes/<stem>.json's not_placed)
        "parts_not_placed": {"drawn": sum(drawn.values()), "not_placed": sum(left_out.values())},
        "per_class": per_class,
        "depth_rms_board_m": float(np.sqrt(np.mean(err**2))) if err.size else None,
        "depth_bias_board_m": float(np.mean(err)) if err.size else None,
        "board_distance_m": z_mean,
        "model_sigma_at_board_m": float(rig.sensor.sigma_z_m(z_mean, float(Kd[0, 0]))),
    }
    atomic_write_json(out / "synth_report.json", report)
    return report


def _returns(
    out: Path, stem: str, rig: Rig, Kd: NDArray[np.float64], shape: tuple[int, ...]
) -> tuple[NDArray[np.intp], NDArray[np.intp], NDArray[np.float64]]:
    """Column, row (in the depth sensor's image) and measured z (metres) of every return of a scene."""
    if rig.aligned:
        depth_mm = read_png_unchanged(out / "depth" / f"{stem}.png")
        row, col = np.nonzero(depth_mm)
        return col, row, depth_mm_to_metres(depth_mm[row, col])
    cloud = np.load(out / "clouds" / f"{stem}.npy").astype(np.float64)
    col = np.rint(cloud[:, 0] / cloud[:, 2] * Kd[0, 0] + Kd[0, 2]).astype(int)
    row = np.rint(cloud[:, 1] / cloud[:, 2] * Kd[1, 1] + Kd[1, 2]).astype(int)
    ok = (col >= 0) & (col < shape[1]) & (row >= 0) & (row < shape[0])
    return col[ok], row[ok], cloud[ok, 2]


def _support_depth_error(
    truth: dict[str, Any],
    rig: Rig,
    Kd: NDArray[np.float64],
    dmask: NDArray[Any],
    col: NDArray[np.intp],
    row: NDArray[np.intp],
    z_meas: NDArray[np.float64],
    kernel: NDArray[np.uint8],
) -> tuple[NDArray[np.float32], float] | None:
    """Measured minus true z on the support's top face (the board's; the table's; the bin's floor), away
    from its edges and the parts; and its mean distance. None with fewer than 100 returns there."""
    support = truth.get("support", {"kind": "board"})
    instance, top_z = (
        (0, 0.0) if support["kind"] == "table" else (BOARD_INSTANCE, float(support.get("top_z_m", BOARD_DIMS_M[2])))
    )
    T_world_from_cam = np.asarray(truth["camera"]["T_world_from_cam"]) if "camera" in truth else rig.T_world_from_cam
    T_depth_from_world = np.linalg.inv(T_world_from_cam @ rig.T_cam_from_depth)
    on_support = dmask[row, col] == instance
    interior = cv2.erode((dmask == instance).astype(np.uint8), kernel) > 0
    sel = on_support & interior[row, col]
    if sel.sum() <= 100:
        return None
    n_w = np.array([0.0, 0.0, 1.0])
    n_d = T_depth_from_world[:3, :3] @ n_w
    p_d = T_depth_from_world[:3, :3] @ np.array([0.0, 0.0, top_z]) + T_depth_from_world[:3, 3]
    if rig.aligned:
        xy = pixel_rays(rig.depth_camera)[row[sel], col[sel]].astype(np.float64)
        ray = np.concatenate([xy, np.ones((len(xy), 1))], axis=1)
    else:
        ray = np.stack([(col[sel] - Kd[0, 2]) / Kd[0, 0], (row[sel] - Kd[1, 2]) / Kd[1, 1], np.ones(sel.sum())], 1)
    z_true = (p_d @ n_d) / (ray @ n_d)
    return (z_meas[sel] - z_true).astype(np.float32), float(np.mean(z_true))


def format_report(report: dict[str, Any]) -> str:
    """The report as a Markdown table (what ``rgbdman synth --report`` prints)."""
    rms_mm = 1000 * (report["depth_rms_board_m"] or float("nan"))
    sigma_mm = 1000 * report["model_sigma_at_board_m"]
    lines = [
        f"{report['scenes']} scenes; board depth RMS {rms_mm:.2f} mm at {report['board_distance_m']:.3f} m "
        f"(model sigma {sigma_mm:.2f} mm); {report.get('distinct_backgrounds', '?')} distinct backgrounds "
        "(table and board textures)",
        "",
        "| class | instances | RGB contrast | depth returns | box w x h (px) |",
        "| --- | --- | --- | --- | --- |",
    ]
    for name, c in report["per_class"].items():
        box = c["box_px"]
        lines.append(
            f"| {name} | {c['instances']} | {c['rgb_contrast'] or float('nan'):.3f} | "
            f"{c['depth_return_fraction'] or float('nan'):.2f} | "
            + (f"{box['w']:.0f} x {box['h']:.0f} |" if box else "- |")
        )
    return "\n".join(lines)

"""Boxes have one home: no box conversion, IoU or greedy matcher outside ``rgbdman.boxes`` (issue 40).

A static check (the sources are parsed, nothing is run) over ``src/rgbdman`` and ``benchmarks``.
What it recognises, written by hand anywhere but ``src/rgbdman/boxes.py``:

* a box conversion: a four-item list or tuple ``[a, b, a + c, b + d]`` (xywh -> xyxy) or
  ``[a, b, c - a, d - b]`` (xyxy -> xywh), a pair ``[p, p + q]`` / ``[p, q - p]`` (the array form,
  ``np.concatenate([b[:, :2], b[:, :2] + b[:, 2:]])``), or ``x + w`` / ``y + h`` of plain names;
* an IoU: a function whose name holds ``iou``, or an assignment to ``union``, ``inter`` or
  ``intersection``;
* a greedy matcher: in a loop, an ``if`` that compares an IoU (an expression whose text holds
  ``iou``) and then takes the match (``break``, an item assignment, ``.add`` / ``.append``).

Late fusion's clustering (``rgbdman.fusion.weighted_boxes_fusion``) picks its cluster with a
conditional expression, not a matcher's ``if``, and is not one: a cluster takes many boxes.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
HOME = Path("src/rgbdman/boxes.py")
#: known copies in files the change of issue 40 item 1 could not edit (their owners move them to
#: rgbdman.boxes): ``path -> what the finding starts with``; each must still be found, so that a
#: fixed one is taken off this list
NOT_YET_MOVED: dict[str, str] = {}
IOU_NAMES = ("union", "inter", "intersection")
TAKES = ("add", "append")  # a matcher's call that records a match
PLAIN_SUMS = ({"x", "x0", "x1"}, {"w", "width"}), ({"y", "y0", "y1"}, {"h", "height"})


def _same(a: ast.AST, b: ast.AST) -> bool:
    return ast.dump(a) == ast.dump(b)


def _sliced(node: ast.expr) -> bool:
    """``b[:, :2]`` and the like: a subscript that holds a slice."""
    return isinstance(node, ast.Subscript) and any(isinstance(n, ast.Slice) for n in ast.walk(node.slice))


def _converts(items: list[ast.expr]) -> bool:
    """``[a, b, a + c, b + d]``, ``[a, b, c - a, d - b]``, or of array slices ``[p, p + q]`` / ``[p, q - p]``."""
    half = len(items) // 2
    if len(items) != 4 and not (len(items) == 2 and _sliced(items[0])):
        return False
    for lo, hi in zip(items[:half], items[half:], strict=True):
        if not isinstance(hi, ast.BinOp):
            return False
        if not (isinstance(hi.op, ast.Add) and _same(hi.left, lo)) and not (
            isinstance(hi.op, ast.Sub) and _same(hi.right, lo)
        ):
            return False
    return True


def _plain_sum(node: ast.BinOp) -> bool:
    """``x + w`` or ``y + h`` of two names (either order)."""
    if not (isinstance(node.op, ast.Add) and isinstance(node.left, ast.Name) and isinstance(node.right, ast.Name)):
        return False
    names = {node.left.id, node.right.id}
    return any(names & a and names & b for a, b in PLAIN_SUMS)


def _takes_match(body: list[ast.stmt]) -> bool:
    for stmt in body:
        for node in ast.walk(stmt):
            if isinstance(node, ast.Break):
                return True
            if isinstance(node, ast.Assign) and any(isinstance(t, ast.Subscript) for t in node.targets):
                return True
            if (
                isinstance(node, ast.Call)
                and isinstance(node.func, ast.Attribute)
                and node.func.attr in ("add", "append")
            ):
                return True
    return False


def box_code(text: str, name: str = "<text>") -> list[str]:
    """``name:line what`` for every hand-written box conversion, IoU or greedy matcher in ``text``."""
    found = []
    for node in ast.walk(ast.parse(text, filename=name)):
        line = getattr(node, "lineno", 0)
        if isinstance(node, (ast.List, ast.Tuple)) and _converts(node.elts):
            found.append(f"{name}:{line} box conversion {ast.unparse(node)[:60]}")
        elif isinstance(node, ast.BinOp) and _plain_sum(node):
            found.append(f"{name}:{line} box conversion {ast.unparse(node)}")
        elif isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)) and "iou" in node.name.lower():
            found.append(f"{name}:{line} IoU function {node.name}")
        elif isinstance(node, ast.Assign) and any(isinstance(t, ast.Name) and t.id in IOU_NAMES for t in node.targets):
            found.append(f"{name}:{line} IoU computation {ast.unparse(node)[:60]}")
        elif isinstance(node, (ast.For, ast.While)):
            for inner in ast.walk(node):
                if (
                    isinstance(inner, ast.If)
                    and isinstance(inner.test, (ast.Compare, ast.BoolOp))
                    and "iou" in ast.unparse(inner.test).lower()
                    and _takes_match(inner.body)
                ):
                    found.append(f"{name}:{inner.lineno} greedy matcher if {ast.unparse(inner.test)[:60]}")
    return sorted(set(found))


def box_code_outside_home(root: Path) -> list[str]:
    """:func:`box_code` of every ``.py`` file under ``root/src/rgbdman`` and ``root/benchmarks`` but ``boxes.py``."""
    found = []
    for folder in ("src/rgbdman", "benchmarks"):
        for path in sorted((root / folder).rglob("*.py")):
            rel = path.relative_to(root)
            if rel != HOME:
                found += box_code(path.read_text(), str(rel))
    return found


def _known(finding: str) -> bool:
    path, _, what = finding.partition(":")
    return path in NOT_YET_MOVED and what.partition(" ")[2].startswith(NOT_YET_MOVED[path])


def test_no_box_conversion_iou_or_matcher_outside_the_boxes_module() -> None:
    found = box_code_outside_home(ROOT)
    new = [f for f in found if not _known(f)]
    assert not new, f"box code outside src/rgbdman/boxes.py (use rgbdman.boxes): {new}"
    still = {f.partition(":")[0] for f in found if _known(f)}
    assert still == set(NOT_YET_MOVED), f"moved to rgbdman.boxes: take {set(NOT_YET_MOVED) - still} off NOT_YET_MOVED"


def test_the_guard_sees_what_the_code_held_before_issue_40() -> None:
    # the shapes the hand-written copies had (loader, evaluation, matching, export, picking, dataset)
    cases = {
        "def coco_to_xyxy(b):\n    x, y, w, h = b\n    return [x, y, x + w, y + h]\n": "box conversion",
        "def f(b):\n    x1, y1, x2, y2 = b\n    return [x1, y1, x2 - x1, y2 - y1]\n": "box conversion",
        "b = np.concatenate([b[:, :2], b[:, :2] + b[:, 2:]], axis=1)\n": "box conversion",
        "x2 = min(x + w, width)\n": "box conversion",
        "def same_class_iou(a, b):\n    return 0.0\n": "IoU function",
        "union = area_a[:, None] + area_b[None, :] - inter\n": "IoU computation",
        "for i, j in order:\n    if iou[i, j] < min_iou:\n        break\n": "greedy matcher",
        "for d in dets:\n    if score(best, d) >= MATCH_IOU:\n        taken[best] = d\n": "greedy matcher",
        "for k in rows:\n    if cand[j] >= iou_threshold:\n        free[j] = False\n": "greedy matcher",
    }
    for text, what in cases.items():
        found = box_code(text)
        assert found and all(what in f for f in found), (text, found)


def test_the_guard_leaves_other_code_alone() -> None:
    # late fusion's clustering, the export's NMS check, a box jittered, a size, a YOLO centre
    fine = (
        "for row in r:\n    j = best if ious[best] > params.iou_threshold else -1\n    members[j].append(row)\n",
        "for d in dets:\n    suppressors = overlap[d] >= nms_iou - 0.01\n    if m is None and suppressors.any():\n"
        "        n += 1\n",
        "box = [x + dx, y + dy, w, h]\n",
        "w, h = size\n",
        "cx = (x + w / 2) / width\n",
        "rows = [a, b]\n",
    )
    for text in fine:
        assert box_code(text) == [], text

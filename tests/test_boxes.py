"""rgbdman.boxes: conversions, IoU and the matchers on boxes whose answers are worked out by hand."""

from __future__ import annotations

import numpy as np
import pytest

from rgbdman.boxes import (
    clip_xyxy,
    coco_to_xyxy,
    greedy_assign,
    greedy_match,
    iou_xywh,
    iou_xyxy,
    match_by_iou,
    same_class_iou_xyxy,
    xywh_from_xyxy,
    xyxy_from_xywh,
    xyxy_to_coco,
)
from rgbdman.errors import InputError


def test_conversions_round_trip_and_agree_with_the_one_box_helpers() -> None:
    xywh = np.array([[10.0, 20.0, 5.0, 8.0], [0.5, 0.25, 3.0, 0.0]])
    xyxy = xyxy_from_xywh(xywh)
    assert xyxy.tolist() == [[10.0, 20.0, 15.0, 28.0], [0.5, 0.25, 3.5, 0.25]]
    assert xywh_from_xyxy(xyxy).tolist() == xywh.tolist()
    assert [coco_to_xyxy(b) for b in xywh.tolist()] == xyxy.tolist()
    assert [xyxy_to_coco(b) for b in xyxy.tolist()] == xywh.tolist()
    assert xyxy_from_xywh(np.zeros((0, 4))).shape == (0, 4) and xywh_from_xyxy([]).shape == (0, 4)


def test_the_one_box_helpers_refuse_what_is_not_four_numbers() -> None:
    with pytest.raises(ValueError):
        coco_to_xyxy([1.0, 2.0, 3.0])
    with pytest.raises(TypeError):
        coco_to_xyxy([None, 2.0, 3.0, 4.0])  # type: ignore[list-item]
    with pytest.raises(InputError, match=r"\[N, 4\]"):
        xyxy_from_xywh([[1.0, 2.0, 3.0]])


def test_iou_by_hand() -> None:
    # 10x10 boxes shifted by 5: intersection 50, union 150; disjoint: 0; a box with itself: 1
    a = [[0.0, 0.0, 10.0, 10.0]]
    b = [[5.0, 0.0, 15.0, 10.0], [20.0, 20.0, 30.0, 30.0], [0.0, 0.0, 10.0, 10.0]]
    assert iou_xyxy(a, b).tolist() == [[pytest.approx(1 / 3), 0.0, 1.0]]
    assert iou_xywh([[0, 0, 10, 10]], [[5, 0, 10, 10]]).tolist() == [[pytest.approx(1 / 3)]]
    assert iou_xyxy([[1.0, 1.0, 1.0, 1.0]], [[1.0, 1.0, 1.0, 1.0]]).tolist() == [[0.0]], "empty union: 0"
    assert iou_xyxy(np.zeros((0, 4)), b).shape == (0, 3)
    assert same_class_iou_xyxy(a, [1], b, [1, 1, 2]).tolist() == [[pytest.approx(1 / 3), 0.0, -1.0]]


def test_clip_cuts_to_the_image_and_empties_boxes_outside_it() -> None:
    out = clip_xyxy([[-2.0, 3.0, 12.0, 30.0], [25.0, 1.0, 40.0, 2.0]], 20, 10)
    assert out.tolist() == [[0.0, 3.0, 12.0, 10.0], [25.0, 1.0, 20.0, 2.0]]
    assert out[1, 2] <= out[1, 0], "a box right of the image is empty"


def test_greedy_matching_takes_boxes_in_score_order_with_cocos_tie_rule() -> None:
    # the first detection overlaps both boxes equally (2/3): COCO gives it the later box, Python's max the first
    ious = iou_xyxy([[2, 0, 12, 10], [5, 0, 15, 10]], [[0, 0, 10, 10], [4, 0, 14, 10]])
    assert ious[0, 0] == ious[0, 1]
    assert greedy_assign(ious).tolist() == [1, -1] and greedy_match(ious).tolist() == [True, False]
    assert greedy_assign(ious, ties="first").tolist() == [0, 1]
    # below the threshold nothing matches; a box is taken once
    assert greedy_assign([[0.49], [0.6]]).tolist() == [-1, 0]
    assert greedy_assign([[0.9], [0.8]]).tolist() == [0, -1]
    assert greedy_assign(np.zeros((2, 0))).tolist() == [-1, -1]
    with pytest.raises(InputError, match="ties"):
        greedy_assign([[0.9]], ties="best")


def test_match_by_iou_pairs_the_highest_overlaps_first() -> None:
    # (0, 1) at 0.9 first; then (1, 0) at 0.8; 0.6 of row 0 is used; 0.2 is below
    assert match_by_iou([[0.6, 0.9], [0.8, 0.2]], 0.5) == [(0, 1), (1, 0)]
    # score order would give row 0 column 0; IoU order gives (1, 0) first and row 0 nothing
    assert match_by_iou([[0.6, -1.0], [0.8, 0.2]], 0.5) == [(1, 0)]
    assert match_by_iou(np.zeros((0, 3)), 0.5) == []

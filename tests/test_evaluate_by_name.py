"""A model's classes matched to a dataset's by name (a twin's model scored on real frames, ``train --also``)."""

from __future__ import annotations

from types import SimpleNamespace

import pytest
import torch

from rgbdman.errors import DataError
from rgbdman.evaluation import check_compatible, coco_results

MANIFEST = {"classes": [{"id": 3, "name": "nut"}, {"id": 7, "name": "gear"}]}  # labels 1 = nut, 2 = gear


def _preds(labels: list[int]) -> list[dict[str, torch.Tensor]]:
    n = len(labels)
    return [
        {
            "boxes": torch.tensor([[0.0, 0.0, 10.0, 10.0]] * n).reshape(n, 4),
            "labels": torch.tensor(labels, dtype=torch.int64),
            "scores": torch.full((n,), 0.9),
        }
    ]


def test_the_same_classes_need_no_mapping() -> None:
    assert check_compatible(SimpleNamespace(classes=["nut", "gear"]), MANIFEST, "m.ckpt") is None


def test_classes_in_another_order_or_with_more_are_matched_by_name() -> None:
    model = SimpleNamespace(classes=["bolt", "gear", "nut"])
    assert check_compatible(model, MANIFEST, "m.ckpt") == ["bolt", "gear", "nut"]
    # the model's label 2 is gear (COCO id 7), 3 is nut (id 3); 1 (bolt) has no category: left out
    out = coco_results(_preds([1, 2, 3]), [{"image_id": torch.tensor(5)}], MANIFEST, ["bolt", "gear", "nut"])
    assert [(d["image_id"], d["category_id"]) for d in out] == [(5, 7), (5, 3)]


def test_a_dataset_class_the_model_lacks_is_refused_naming_it() -> None:
    with pytest.raises(DataError, match=r"\['gear'\] are not among the checkpoint's classes"):
        check_compatible(SimpleNamespace(classes=["nut", "bolt"]), MANIFEST, "m.ckpt")

"""Train/val/test splits that do not leak (``build-dataset --split``, ``--split-by``, ``--split-file``).

Three ways, recorded in ``dataset.json``'s ``split`` so a reader knows how a number was made:

* **random** (the paper's): a seeded permutation of the images;
* **by group**: whole groups go to one split, so near-identical frames of one video
  sequence or one scene never sit on both sides. The group of an image is a field
  of its COCO image record (``--split-by sequence``) or the first capture group of a
  regular expression on its file name (``--split-by 'name:^(seq\\d+)_'``). The
  requested sizes then apply to groups, as near as the group sizes allow;
* **from a file**: a JSON object or a two-column CSV mapping each stem to
  ``train``/``val``/``test``, taken as is.

Sizes are fractions summing to 1 (``0.75,0.15,0.10``) or image counts summing to the
number of images (``100,20,200``). :func:`split_warnings` flags what makes a test
score meaningless: an empty split, a class tested but never trained, and test frames
that are near-copies of a training frame (a perceptual hash of downscaled images).
"""

from __future__ import annotations

import csv
import hashlib
import io
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from rgbdman.errors import ConfigError, DataError

SPLITS = ("train", "val", "test")
#: The paper's 226 / 45 / 30 of 301 images.
DEFAULT_SPLIT_FRACTIONS = (0.75, 0.15, 0.10)
#: Hamming distance (of 256 bits) at or under which two frames count as near-copies.
NEAR_DUPLICATE_BITS = 12


@dataclass(frozen=True)
class SplitSpec:
    """How to split: sizes (fractions or counts), an optional group key, or a split file.

    Attributes:
        sizes: train/val/test fractions (summing to 1) or image counts.
        counts: ``sizes`` are image counts, not fractions.
        by: the group key: a COCO image field, or ``"name:REGEX"``; None for single images.
        file: a split file (JSON or CSV, stem -> split); overrides the rest.
        seed: seeds the random order of images or groups.

    Example:
        >>> SplitSpec.parse("100,20,200").counts, SplitSpec.parse("0.8,0.1,0.1").sizes
        (True, (0.8, 0.1, 0.1))
    """

    sizes: tuple[float, float, float] = DEFAULT_SPLIT_FRACTIONS
    counts: bool = False
    by: str | None = None
    file: Path | None = None
    seed: int = 0

    @classmethod
    def parse(cls, text: str, **kw: Any) -> SplitSpec:
        """``"0.75,0.15,0.10"`` (fractions) or ``"100,20,200"`` (counts: all integers)."""
        parts = [p.strip() for p in text.split(",")]
        try:
            values = [float(p) for p in parts]
        except ValueError:
            raise ConfigError(f"--split must be 3 numbers separated by commas, got {text!r}") from None
        if len(values) != 3 or any(not np.isfinite(v) or v < 0 for v in values):
            raise ConfigError(f"--split must be 3 non-negative numbers (train,val,test), got {text!r}")
        counts = all(re.fullmatch(r"\d+", p) for p in parts) and sum(values) > 1
        if not counts and not np.isclose(sum(values), 1.0):
            raise ConfigError(f"--split fractions must sum to 1 (or give 3 whole image counts), got {text!r}")
        return cls(sizes=(values[0], values[1], values[2]), counts=counts, **kw)

    def to_json(self) -> dict[str, Any]:
        return {
            "sizes": list(self.sizes),
            "counts": self.counts,
            "by": self.by,
            "file": None if self.file is None else str(self.file),
            "seed": self.seed,
        }


def split_sizes(n: int, fractions: Sequence[float] = DEFAULT_SPLIT_FRACTIONS) -> tuple[int, int, int]:
    """Sizes of train/val/test: val and test rounded from their fractions, train the rest.

    Example:
        >>> split_sizes(301)
        (226, 45, 30)
    """
    if len(fractions) != 3 or any(f < 0 for f in fractions) or not np.isclose(sum(fractions), 1.0):
        raise ConfigError(f"split fractions must be 3 non-negative numbers summing to 1, got {fractions}")
    n_val = round(n * fractions[1])
    n_test = round(n * fractions[2])
    if n_val + n_test > n:
        raise ConfigError(f"{n} images cannot be split as {fractions}")
    return n - n_val - n_test, n_val, n_test


def target_sizes(n: int, spec: SplitSpec) -> tuple[int, int, int]:
    """Image counts asked for by ``spec`` for ``n`` images."""
    if not spec.counts:
        return split_sizes(n, spec.sizes)
    sizes = tuple(int(v) for v in spec.sizes)
    if sum(sizes) != n:
        raise ConfigError(f"--split counts {list(sizes)} add up to {sum(sizes)}, but the capture has {n} images")
    return sizes[0], sizes[1], sizes[2]


def assign_splits(
    stems: Sequence[str], *, seed: int, fractions: Sequence[float] = DEFAULT_SPLIT_FRACTIONS
) -> dict[str, list[str]]:
    """Random, seeded split of ``stems`` into train/val/test by fractions (each list sorted).

    Example:
        >>> {k: len(v) for k, v in assign_splits([f"s{i}" for i in range(10)], seed=0).items()}
        {'train': 7, 'val': 2, 'test': 1}
    """
    return _random_split(stems, split_sizes(len(stems), fractions), seed)


def _random_split(stems: Sequence[str], sizes: tuple[int, int, int], seed: int) -> dict[str, list[str]]:
    n_train, n_val, _ = sizes
    order = np.random.default_rng(seed).permutation(len(stems))
    shuffled = [stems[i] for i in order]
    parts = (shuffled[:n_train], shuffled[n_train : n_train + n_val], shuffled[n_train + n_val :])
    return {name: sorted(part) for name, part in zip(SPLITS, parts, strict=True)}


def group_of_images(images: Sequence[Mapping[str, Any]], key: str, *, source: Path) -> dict[str, str]:
    """Stem -> group name of COCO image records, by field ``key`` or ``"name:REGEX"`` on the file name.

    Example:
        >>> group_of_images([{"file_name": "seq2_0001.png"}], "name:^(seq\\\\d+)_", source=Path("a.json"))
        {'seq2_0001': 'seq2'}

    Raises:
        DataError: naming ``source``: a bad regex, or an image without the field / a match.
    """
    pattern = None
    if key.startswith("name:"):
        try:
            pattern = re.compile(key[5:])
        except re.error as e:
            raise DataError(source, f"--split-by {key!r}: not a valid regular expression ({e})") from None
        if pattern.groups < 1:
            raise DataError(source, f"--split-by {key!r}: the regular expression needs a capture group")
    groups: dict[str, str] = {}
    for img in images:
        name = str(img["file_name"])
        stem = Path(name).stem
        if pattern is not None:
            m = pattern.search(Path(name).name)
            if m is None or m.group(1) is None:
                raise DataError(source, f"--split-by {key!r}: file name {name!r} does not match")
            groups[stem] = m.group(1)
        elif key not in img:
            raise DataError(
                source,
                f"--split-by {key!r}: image {img.get('id')} ({name}) has no field {key!r} "
                f"(fields: {sorted(img)}; or use 'name:REGEX')",
            )
        else:
            groups[stem] = str(img[key])
    return groups


def group_split(groups: Mapping[str, str], sizes: tuple[int, int, int], seed: int) -> dict[str, list[str]]:
    """Whole groups to splits, each to the split furthest below its target (largest groups first).

    The groups are shuffled by ``seed``, then taken largest first; ties in size keep the
    shuffled order. Each list of stems is sorted.

    Example:
        >>> g = {f"{s}{i}": s for s, n in (("a", 5), ("b", 3), ("c", 2)) for i in range(n)}
        >>> {k: len(v) for k, v in group_split(g, (5, 3, 2), seed=0).items()}
        {'train': 5, 'val': 3, 'test': 2}
    """
    members: dict[str, list[str]] = {}
    for stem, g in groups.items():
        members.setdefault(g, []).append(stem)
    names = sorted(members)
    order = [names[i] for i in np.random.default_rng(seed).permutation(len(names))]
    order.sort(key=lambda g: -len(members[g]))  # stable: the shuffle decides among equal sizes
    out: dict[str, list[str]] = {s: [] for s in SPLITS}
    for g in order:
        deficit = [sizes[i] - len(out[s]) for i, s in enumerate(SPLITS)]
        out[SPLITS[int(np.argmax(deficit))]].extend(members[g])
    return {s: sorted(v) for s, v in out.items()}


def read_split_file(path: Path, stems: Sequence[str]) -> dict[str, list[str]]:
    """A split file: JSON ``{stem: split}`` or CSV rows ``stem,split`` (a header row is allowed).

    Raises:
        DataError: naming ``path``: unreadable, a split name other than train/val/test,
            stems missing from the file, or stems the capture does not have.
    """
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise DataError(path, f"cannot read the split file ({e})") from None
    mapping: dict[str, str] = {}
    if path.suffix.lower() == ".json":
        import json

        try:
            obj = json.loads(text)
        except json.JSONDecodeError as e:
            raise DataError(path, f"not valid JSON ({e})") from None
        if not isinstance(obj, dict) or not all(isinstance(v, str) for v in obj.values()):
            raise DataError(path, 'a JSON split file must be an object {"<stem>": "train" | "val" | "test"}')
        for k, v in obj.items():
            key = _stem_of(str(k), stems)
            if key in mapping:
                raise DataError(path, f"stem {key!r} appears twice")
            mapping[key] = v
    else:
        for i, row in enumerate(csv.reader(io.StringIO(text))):
            if not row or not "".join(row).strip():
                continue
            if len(row) != 2:
                raise DataError(path, f"row {i + 1} has {len(row)} columns; expected stem,split")
            stem, split = row[0].strip(), row[1].strip()
            if i == 0 and split.lower() not in SPLITS:
                continue  # a header
            key = _stem_of(stem, stems)
            if key in mapping:
                raise DataError(path, f"stem {key!r} appears twice")
            mapping[key] = split
    bad = sorted({v for v in mapping.values() if v not in SPLITS})
    if bad:
        raise DataError(path, f"split names must be train, val or test; found {bad}")
    missing = sorted(set(stems) - set(mapping))
    extra = sorted(set(mapping) - set(stems))
    if missing or extra:
        parts = []
        if missing:
            parts.append(f"{len(missing)} stem(s) of the capture are not in it: {_few(missing)}")
        if extra:
            parts.append(f"{len(extra)} stem(s) are not in the capture: {_few(extra)}")
        raise DataError(path, "; ".join(parts))
    return {s: sorted(k for k, v in mapping.items() if v == s) for s in SPLITS}


def _stem_of(name: str, stems: Sequence[str]) -> str:
    """A split file's entry as a stem: as written when the capture has it (a stem may hold dots), else unsuffixed."""
    return name if name in stems or "." not in name else Path(name).stem


def _few(items: Sequence[str], n: int = 8) -> str:
    return ", ".join(items[:n]) + (f" and {len(items) - n} more" if len(items) > n else "")


def make_split(
    stems: Sequence[str], images: Sequence[Mapping[str, Any]], spec: SplitSpec, *, source: Path
) -> tuple[dict[str, list[str]], dict[str, Any]]:
    """Split the capture's stems as ``spec`` says; return the splits and their record for ``dataset.json``.

    Args:
        stems: the annotated frames' stems.
        images: their COCO image records (for ``spec.by``).
        source: the annotations file, named in errors.
    """
    if spec.file is not None:
        splits = read_split_file(spec.file, stems)
        digest = hashlib.sha256(spec.file.read_bytes()).hexdigest()
        record: dict[str, Any] = {"method": "file", "file": str(spec.file), "sha256": digest}
    elif spec.by is not None:
        groups = group_of_images(images, spec.by, source=source)
        try:
            splits = group_split(groups, target_sizes(len(stems), spec), spec.seed)
        except ConfigError as e:
            raise DataError(source, str(e)) from None
        record = {
            "method": "group",
            "key": spec.by,
            "seed": spec.seed,
            "requested": list(target_sizes(len(stems), spec)),
            "groups": {s: sorted({groups[st] for st in splits[s]}) for s in SPLITS},
        }
    else:
        try:
            splits = _random_split(stems, target_sizes(len(stems), spec), spec.seed)
        except ConfigError as e:
            raise DataError(source, str(e)) from None
        record = {"method": "random", "seed": spec.seed, "requested": list(target_sizes(len(stems), spec))}
    record["images"] = {s: len(splits[s]) for s in SPLITS}
    return splits, record


def classes_with_boxes(
    splits: Mapping[str, Sequence[str]], boxes_by_stem: Mapping[str, Sequence[str]]
) -> dict[str, list[str]]:
    """Per split, the sorted class names that have at least one box."""
    return {s: sorted({c for stem in splits[s] for c in boxes_by_stem.get(stem, ())}) for s in SPLITS}


def dhash(image_path: Path, *, side: int = 16) -> NDArray[np.bool_]:
    """A ``side * side``-bit difference hash of an image: grey, downscaled, each pixel brighter than its right one.

    Downscaling to ``(side + 1) x side`` keeps the layout of a frame and drops noise and
    small motions, so consecutive video frames hash alike and different scenes do not.
    """
    grey = cv2.imread(str(image_path), cv2.IMREAD_REDUCED_GRAYSCALE_4)
    if grey is None:
        raise DataError(image_path, "not a readable image")
    small = cv2.resize(grey, (side + 1, side), interpolation=cv2.INTER_AREA).astype(np.int16)
    return np.asarray(small[:, 1:] > small[:, :-1]).ravel()


def near_duplicates(
    train: Mapping[str, NDArray[np.bool_]], other: Mapping[str, NDArray[np.bool_]], *, bits: int = NEAR_DUPLICATE_BITS
) -> dict[str, str]:
    """Frames of ``other`` whose nearest ``train`` frame differs in at most ``bits`` hash bits: stem -> train stem."""
    if not train or not other:
        return {}
    names = list(train)
    codes = np.stack([train[n] for n in names])
    found: dict[str, str] = {}
    for stem, h in other.items():
        dist = np.count_nonzero(codes != h[None], axis=1)
        i = int(np.argmin(dist))
        if dist[i] <= bits:
            found[stem] = names[i]
    return found


def split_warnings(
    splits: Mapping[str, Sequence[str]],
    coverage: Mapping[str, Sequence[str]],
    duplicates: Mapping[str, Mapping[str, str]],
) -> list[str]:
    """One line per problem: empty splits, classes tested but not trained, near-copies across splits."""
    out = [f"the {s} split is empty" for s in SPLITS if not splits[s]]
    for s in ("val", "test"):
        untrained = sorted(set(coverage[s]) - set(coverage["train"]))
        if untrained:
            out.append(f"class(es) {', '.join(untrained)} have boxes in {s} but none in train")
    for s, found in duplicates.items():
        if found:
            example = next(iter(found.items()))
            out.append(
                f"{len(found)} of {len(splits[s])} {s} frame(s) are near-copies of a train frame "
                f"(e.g. {example[0]} ~ {example[1]}); split by scene or sequence with --split-by"
            )
    return out

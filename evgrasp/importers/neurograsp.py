"""Importer for the Neuro-Grasp release (Cao et al. 2022): DAVIS346 event frames, several grasps.

Expected layout (see docs/datasets.md)::

    DIR/
      classes.txt              optional: one class name per line, fixes the class order
      frame_classes.csv        optional: header ``frame,class``, the class of each frame number
      Images_dvs_bg/           the frame folder (``--images``; default: the one Images* folder,
                               preferring Images_dvs_bg, then a name with "dvs")
        NNNNNN.png             one image per frame, or channel folders frequency/ sae/ lif/,
        | <object>/...         or one such folder per object (the folder name is the class)
      Annotations*/            NNNNNN.txt per frame (``--annotations``), mirroring <object>/
                               folders if the frames have them; or NNNNNN.txt beside the images

A frame's class is its object folder's name, else its ``frame_classes.csv`` entry, else the
label of its ``label x1 y1 x2 y2`` lines; a labelled frame with none of these is an error.
"""

from __future__ import annotations

import csv
import os
from pathlib import Path
from typing import Any

from evgrasp.errors import FormatError
from evgrasp.importers.common import (
    FrameEntry,
    FrameKey,
    ImportOptions,
    Release,
    class_list,
    describe_channels,
    fixed_class_order,
    frame_key,
    list_files,
    pair_frames,
    scan_frame_folder,
    subdirs,
    write_release,
)


def _pick_folder(root: Path, name: str | None, prefix: str, option: str) -> Path | None:
    """The sub-folder named ``name`` (any case), or the single/preferred one starting with prefix."""
    dirs = subdirs(root)
    if name is not None:
        hits = [d for d in dirs if d.name.lower() == name.lower()]
        if not hits:
            raise FormatError(root, f"no folder {name!r} ({option})")
        return hits[0]
    cands = [d for d in dirs if d.name.lower().startswith(prefix)]
    if len(cands) <= 1:
        return cands[0] if cands else None
    for pick in ([d for d in cands if d.name.lower() == f"{prefix}_dvs_bg"],
                 [d for d in cands if "dvs" in d.name.lower()]):
        if len(pick) == 1:
            return pick[0]
    raise FormatError(root, f"several {prefix}* folders ({', '.join(d.name for d in cands)}); "
                            f"choose one with {option}")


def read_frame_classes(root: Path) -> dict[FrameKey, str] | None:
    """``root/frame_classes.csv`` (header ``frame,class``) as frame number -> class, or None."""
    path = root / "frame_classes.csv"
    if not path.is_file():
        return None
    try:
        rows = list(csv.reader(path.read_text(encoding="utf-8-sig").splitlines()))
    except (OSError, UnicodeDecodeError) as exc:
        raise FormatError(path, f"cannot read frame classes ({exc})") from None
    if not rows or [c.strip().lower() for c in rows[0]] != ["frame", "class"]:
        raise FormatError(path, "line 1: header must be frame,class")
    table: dict[FrameKey, str] = {}
    for n, row in enumerate(rows[1:], start=2):
        if not row or all(not c.strip() for c in row):
            continue
        if len(row) != 2 or not row[0].strip() or not row[1].strip():
            raise FormatError(path, f"line {n}: expected 'frame,class', found {','.join(row)!r}")
        key = frame_key(Path(row[0].strip()))
        if key in table:
            raise FormatError(path, f"line {n}: frame {row[0].strip()} listed twice")
        table[key] = row[1].strip()
    return table


def scan_neurograsp(root: str | os.PathLike, opts: ImportOptions, images: str | None = None,
                    annotations: str | None = None) -> Release:
    """Find and parse everything of a Neuro-Grasp release (no image is read yet)."""
    root = Path(root)
    if not root.is_dir():
        raise FormatError(root, "not a folder (expected the Neuro-Grasp release folder)")
    image_dir = _pick_folder(root, images, "images", "--images")
    if image_dir is None:
        if scan_frame_folder(root, opts.channels) is None:
            raise FormatError(root, "no Images* folder (expected e.g. Images_dvs_bg/NNNNNN.png)")
        image_dir = root
    note_dir = _pick_folder(root, annotations, "annotation", "--annotations")
    frame_classes = read_frame_classes(root)
    # (folder holding the frames, folder of its annotations or None, object class or None)
    groups: list[tuple[Path, Path | None, str | None]] = []
    flat = scan_frame_folder(image_dir, opts.channels)
    if flat is not None:
        groups.append((image_dir, note_dir, None))
    else:
        objects = subdirs(image_dir)
        if not objects:
            raise FormatError(image_dir, "no frames (expected NNNNNN.png, channel folders "
                                         "frequency/ sae/ lif/ or object folders)")
        by_name = {d.name.lower(): d for d in subdirs(note_dir)} if note_dir else {}
        for obj in objects:
            groups.append((obj, by_name.pop(obj.name.lower(), None), obj.name))
        if note_dir is not None:
            for p in list_files(note_dir, {".txt"}):
                raise FormatError(p, "annotation file outside the object folders of the frames")
            for d in by_name.values():
                raise FormatError(d, f"annotation folder has no frame folder in {image_dir}")
    entries: list[FrameEntry] = []
    sources: list[str] = []
    channels: list[str] | None = None
    for rec, (folder, notes_in, obj_class) in enumerate(groups):
        found = flat if obj_class is None else scan_frame_folder(folder, opts.channels)
        if found is None:
            raise FormatError(folder, "no frames (expected NNNNNN.png or channel folders)")
        if rec == 0:
            channels = found[0]
        elif found[0] != channels:
            raise FormatError(folder, f"frames are {describe_channels(found[0])}, but those of "
                                      f"{groups[0][0]} are {describe_channels(channels)}")
        beside = folder if folder != root else None
        notes = (list_files(notes_in, {".txt"}) if notes_in else []) + (
            list_files(beside, {".txt"}) if beside else [])
        sources.append(os.path.relpath(folder, root))
        for e in pair_frames(found[1], notes, rec, opts):
            e.class_name = obj_class or (frame_classes or {}).get(e.key) or (
                e.grasps.label if e.grasps is not None else None)
            if e.class_name is None and e.grasps is not None:
                raise FormatError(e.grasps.path, "no class for this frame: put the frames in "
                                  "object folders, list it in frame_classes.csv or use "
                                  "'label x1 y1 x2 y2' lines")
            entries.append(e)
    classes = class_list(entries, fixed_class_order(root), root)
    return Release(root, "neurograsp", entries, sources, classes, channels)


def import_neurograsp(root: str | os.PathLike, out: str | os.PathLike,
                      opts: ImportOptions | None = None, images: str | None = None,
                      annotations: str | None = None) -> dict[str, Any]:
    """Convert a Neuro-Grasp release folder into a frames file; returns a summary dict.

    Any file not understood is a :class:`~evgrasp.errors.FormatError` naming it, and ``out`` is
    then not written.
    """
    opts = opts or ImportOptions()
    return write_release(scan_neurograsp(root, opts, images, annotations), out, opts)

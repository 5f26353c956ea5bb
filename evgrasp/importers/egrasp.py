"""Importer for the E-Grasp release (Li et al. 2020): 91 objects, frames of 20 ms windows.

Expected layout (see docs/datasets.md)::

    DIR/
      classes.txt                  optional: one class name per line, fixes the class order
      <object>/                    one folder per object; its name is the class
        [<sequence>/]              optional: several recordings of the object
          frequency/ sae/ lif/     channel folders (any subset, any case), NNNNNN.png each
          | images/ (or frames/)   or one image per frame (grayscale or colour)
          | NNNNNN.png             or the images right in the folder
          annotations/ (labels/, grasps/, rects/ ...)   NNNNNN.txt, or NNNNNN.txt beside the images

or encoding first: ``DIR/{frequency,sae,lif}/<object>/NNNNNN.png`` with
``DIR/annotations/<object>/NNNNNN.txt``.

The class comes from the object folder; a ``label`` field in ``label x1 y1 x2 y2`` lines is
not used for it.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from evgrasp.errors import FormatError
from evgrasp.importers.common import (
    FrameEntry,
    FrameKey,
    ImportOptions,
    Release,
    annotation_folders,
    channel_folders,
    class_list,
    describe_channels,
    fixed_class_order,
    list_files,
    natural_key,
    pair_frames,
    scan_frame_folder,
    subdirs,
    write_release,
)

#: E-Grasp frames encode 20 ms windows (docs/datasets.md)
EGRASP_WINDOW_US = 20_000
IMAGE_FOLDER_PREFIXES = ("image", "frame")
NO_FRAMES = ("no frames (expected channel folders frequency/ sae/ lif/, an images/ folder or "
             "image files)")


def locate_frames(folder: Path, channels: tuple[str, ...] | None
                  ) -> tuple[list[str] | None, dict[FrameKey, list[Path]], list[Path]] | None:
    """Frames of one sequence folder and its annotation files; None if it holds no frames."""
    notes = [p for d in annotation_folders(folder) for p in list_files(d, {".txt"})]
    found = scan_frame_folder(folder, channels)
    if found is not None:
        return found[0], found[1], notes + list_files(folder, {".txt"})
    image_dirs = [d for d in subdirs(folder)
                  if d.name.lower().startswith(IMAGE_FOLDER_PREFIXES)]
    if len(image_dirs) > 1:
        raise FormatError(folder, f"several image folders: {', '.join(d.name for d in image_dirs)}")
    if image_dirs:
        found = scan_frame_folder(image_dirs[0], channels)
        if found is None:
            raise FormatError(image_dirs[0], "image folder holds no images")
        return found[0], found[1], notes + list_files(image_dirs[0], {".txt"})
    return None


def _object_first(root: Path, objects: list[Path], opts: ImportOptions) -> list[tuple]:
    """(sequence folder, class, (channels, frames, annotation files)) of DIR/<object>/... ."""
    seqs = []
    for obj in objects:
        found = locate_frames(obj, opts.channels)
        if found is not None:
            seqs.append((obj, obj.name, found))
            continue
        subs = [d for d in subdirs(obj) if d not in annotation_folders(obj)]
        if not subs:
            raise FormatError(obj, NO_FRAMES)
        for sub in subs:
            found = locate_frames(sub, opts.channels)
            if found is None:
                raise FormatError(sub, NO_FRAMES)
            seqs.append((sub, obj.name, found))
    return seqs


def _encoding_first(root: Path, chans: list[tuple[str, Path]], opts: ImportOptions) -> list[tuple]:
    """The same for DIR/{frequency,sae,lif}/<object>/ with DIR/annotations/<object>/."""
    names: dict[str, Path] = {}
    for _, d in chans:
        for obj in subdirs(d):
            names.setdefault(obj.name, obj)
    for name, first in names.items():
        for _, d in chans:
            if not (d / name).is_dir():
                raise FormatError(first, f"object folder has no counterpart in {d}")
    note_dirs = {o.name.lower(): o for a in annotation_folders(root) for o in subdirs(a)}
    for a in annotation_folders(root):
        for p in list_files(a, {".txt"}):
            raise FormatError(p, "annotation file outside the object folders")
    seqs = []
    for name in sorted(names, key=natural_key):
        found = scan_frame_folder(root, opts.channels, sub=name)
        if found is None:
            raise FormatError(names[name], "object folder holds no images")
        note_dir = note_dirs.pop(name.lower(), None)
        notes = list_files(note_dir, {".txt"}) if note_dir else []
        seqs.append((names[name], name, (found[0], found[1], notes)))
    for d in note_dirs.values():
        raise FormatError(d, "annotation folder has no object folder of the same name")
    return seqs


def scan_egrasp(root: str | os.PathLike, opts: ImportOptions) -> Release:
    """Find and parse everything of an E-Grasp release (no image is read yet)."""
    root = Path(root)
    if not root.is_dir():
        raise FormatError(root, "not a folder (expected the E-Grasp release folder)")
    chans = channel_folders(root, opts.channels)
    if chans:
        seqs = _encoding_first(root, chans, opts)
    else:
        seqs = _object_first(root, subdirs(root), opts)
    if not seqs:
        raise FormatError(root, "no object folders (expected DIR/<object>/...)")
    entries: list[FrameEntry] = []
    sources: list[str] = []
    channels = seqs[0][2][0]
    for rec, (seq, class_name, (seq_channels, frames, notes)) in enumerate(seqs):
        if seq_channels != channels:
            raise FormatError(seq, f"frames are {describe_channels(seq_channels)}, but those of "
                                   f"{seqs[0][0]} are {describe_channels(channels)}")
        sources.append(os.path.relpath(seq, root))
        for e in pair_frames(frames, notes, rec, opts):
            e.class_name = class_name
            entries.append(e)
    classes = class_list(entries, fixed_class_order(root), root)
    return Release(root, "egrasp", entries, sources, classes, channels,
                   default_window_us=EGRASP_WINDOW_US)


def import_egrasp(root: str | os.PathLike, out: str | os.PathLike,
                  opts: ImportOptions | None = None) -> dict[str, Any]:
    """Convert an E-Grasp release folder into a frames file; returns a summary dict.

    Any file not understood is a :class:`~evgrasp.errors.FormatError` naming it, and ``out`` is
    then not written.
    """
    opts = opts or ImportOptions()
    return write_release(scan_egrasp(root, opts), out, opts)

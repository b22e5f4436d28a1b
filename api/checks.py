"""What a job submit checks in the request: bounded work, whatever the upload holds.

Only headers and small text files are read here; no pixel is decoded. Per tile:

- exactly one ``.lp``; it is read line by line (lines of at most :data:`pipeline.io.lp.MAX_LINE`)
  and at most one row per image of the tile: a row past them is the problem, and the rest of the
  file is not read, so a 40 MB ``.lp`` costs what its first rows cost; then its own checks;
- each listed image is present, and its header (read once, however many rows name it) claims no more
  than ``max_image_pixels``;
- ``capture.json``, when present: at most ``max_capture_json_bytes``, UTF-8, JSON (nesting
  included), and the fields :class:`pipeline.io.capture.CaptureMeta` knows.

The checks that need pixels (truncated data, sizes that disagree) run in the job, which names them in
its error. Every problem is ``{"tile", "path", "line", "message"}`` with ``path`` relative to the
campaign.
"""

from __future__ import annotations

import json
import re
from collections import Counter
from pathlib import Path, PureWindowsPath

from pydantic import ValidationError

from pipeline.errors import CaptureError
from pipeline.io.capture import CaptureMeta
from pipeline.io.images import IMAGE_SUFFIXES, ImageReadError, image_header
from pipeline.io.lp import read_lp

CAPTURE_JSON = "capture.json"


def _problem(tile: str, path: str, message: str, line: int | None = None) -> dict:
    return {"tile": tile, "path": path, "line": line, "message": message}


class LocalTile:
    """A tile's files in a local folder."""

    def __init__(self, folder: Path):
        self.folder = Path(folder)

    def path(self, name: str) -> Path:
        return self.folder / name

    def header(self, name: str):
        return image_header(self.folder / name)


class StoreTile:
    """A tile's files in an fsspec store: the small text files are fetched into ``scratch``, an image
    is opened in the store and only its header's bytes are read."""

    def __init__(self, fs, base: str, scratch: Path):
        self.fs, self.base, self.scratch = fs, base.rstrip("/"), Path(scratch)

    def path(self, name: str) -> Path:
        local = self.scratch / name
        if not local.exists():
            self.scratch.mkdir(parents=True, exist_ok=True)
            self.fs.get_file(f"{self.base}/{name}", str(local))
        return local

    def header(self, name: str):
        with self.fs.open(f"{self.base}/{name}", "rb", block_size=256 * 1024) as fh:
            return image_header(Path(name), file=fh)


def listed_file(name: str, names: set[str]) -> str | None:
    """The stored file a ``.lp`` row names (a tile is flat: the name as written, else its base name,
    Windows paths included), or None when it was not uploaded."""
    if name in names:
        return name
    base = PureWindowsPath(name).name if "\\" in name else Path(name).name
    return base if base in names else None


def check_tile(files: LocalTile | StoreTile, tile: str, names: list[str], *, max_image_pixels: int,
               max_capture_json_bytes: int) -> list[dict]:
    """Problems of one tile's capture set (its stored file ``names``, read through ``files``).

    The ``.lp`` is read line by line, at most one row per image of the tile: a row past them is one
    problem and the rest is not read (nor held in memory).
    """
    problems: list[dict] = []
    stored = set(names)
    lps = sorted(n for n in names if n.lower().endswith(".lp"))
    images = [n for n in names if Path(n).suffix.lower() in IMAGE_SUFFIXES]
    if not lps:
        problems.append(_problem(tile, tile, "no .lp light file in the tile: upload one"))
    elif len(lps) > 1:
        problems.append(_problem(tile, tile, f"more than one .lp light file ({', '.join(lps)}): keep exactly one"))
    if CAPTURE_JSON in stored:
        problems += _check_meta(files.path(CAPTURE_JSON), f"{tile}/{CAPTURE_JSON}", tile, max_capture_json_bytes)
    if len(lps) != 1:
        return problems
    lp = files.path(lps[0])
    shown = f"{tile}/{lps[0]}"
    try:  # streamed, at most one row per image read
        lightfile = read_lp(lp, max_rows=len(images))
    except CaptureError as exc:
        return problems + [_problem(tile, shown, p.message, p.line) for p in exc.problems]
    problems += [_problem(tile, shown, p.message, p.line) for p in lightfile.problems]
    seen: set[str] = set()
    infos: dict[str, object] = {}
    for name, line in zip(lightfile.names, lightfile.lines):
        found = listed_file(name, stored)
        if found is None:
            problems.append(_problem(tile, shown, f"image {Path(name).name!r} is listed but missing (not "
                                                  "uploaded): upload it or remove the row", line))
            continue
        if found in seen:
            continue
        seen.add(found)
        rel = f"{tile}/{found}"
        try:
            info = files.header(found)
        except ImageReadError as exc:
            text = re.sub(r"'?/[^\s']*/" + re.escape(found) + "'?", found, str(exc))  # no server path,
            text = re.sub(r"<[^>]*>", found, text)  # no store address (a file object's repr)
            problems.append(_problem(tile, rel, f"{text}: replace or re-export it"))
            continue
        infos[rel] = info
        pixels = info.width * info.height
        if pixels > max_image_pixels:
            problems.append(_problem(tile, rel, f"its header claims {info.width} x {info.height} = {pixels} pixels, "
                                                f"more than the limit of {max_image_pixels} (max_image_pixels): "
                                                "split or downscale the image"))
    return problems + _disagreeing(tile, infos)


def _disagreeing(tile: str, infos: dict) -> list[dict]:
    """Images whose size, channel count or bit depth differ from the majority of the set (headers)."""
    problems = []
    for label, key, shown in (("size", lambda i: (i.width, i.height), lambda v: f"{v[0]}x{v[1]}"),
                              ("channel count", lambda i: i.channels, str),
                              ("bit depth", lambda i: i.bit_depth, lambda v: f"{v}-bit")):
        counts = Counter(key(i) for i in infos.values())
        if len(counts) < 2:
            continue
        majority = counts.most_common(1)[0][0]
        problems += [_problem(tile, rel, f"{label} {shown(key(i))} differs from the rest of the set "
                                         f"({shown(majority)}); every image must match")
                     for rel, i in infos.items() if key(i) != majority]
    return problems


def _check_meta(path: Path, shown: str, tile: str, limit: int) -> list[dict]:
    size = path.stat().st_size
    if size > limit:
        return [_problem(tile, shown, f"{size} bytes, more than the limit of {limit} (max_capture_json_bytes)")]
    data = path.read_bytes()
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        return [_problem(tile, shown, f"not UTF-8 text (byte {exc.start}): save it as UTF-8")]
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as exc:
        return [_problem(tile, shown, f"not valid JSON ({exc.msg}, column {exc.colno})", exc.lineno)]
    except RecursionError:
        return [_problem(tile, shown, "JSON nested too deeply: capture.json is a flat object of fields")]
    if not isinstance(doc, dict):
        return [_problem(tile, shown, "must hold a JSON object")]
    try:
        CaptureMeta.model_validate(doc)
    except ValidationError as exc:
        return [_problem(tile, shown, f"field {'.'.join(str(p) for p in e['loc']) or '(top level)'!r}: {e['msg']}")
                for e in exc.errors()[:20]]
    except RecursionError:
        return [_problem(tile, shown, "JSON nested too deeply: capture.json is a flat object of fields")]
    return []

"""Archives of a tile (zip, tar, tar.gz / .bz2 / .xz): checked before and while they are unpacked.

Refused (4xx, nothing stored): absolute paths, ``..``, links, devices, nested folders, more than
``max_members`` members (folders count), more than ``max_bytes`` unpacked, a ratio above
``max_ratio`` (per member and overall; members under :data:`RATIO_MIN_BYTES` are exempt), a member
larger than its header says.

The libraries read some headers whole before a caller sees them: :mod:`tarfile` a GNU long name
(``././@LongLink``) or a PAX header of any size, :mod:`zipfile` the whole central directory. So
before either opens an archive, :func:`scan_tar` walks the raw 512-byte headers of the
decompressed tar stream (long names and PAX headers of at most :data:`MAX_META_BYTES`, every
member counted, the declared sizes summed against the limits before their data is skipped), and
:func:`zip_directory` reads the zip's end-of-central-directory record (entry count and directory
size). A 400-byte archive declaring a 300 MB name or 200 000 folders is refused at its first
header past the limit.
"""

from __future__ import annotations

import bz2
import gzip
import lzma
import re
import stat
import struct
import tarfile
import zipfile
import zlib
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path, PurePosixPath

from api.storage import Storage, StoredFile, UploadRefused, check_file_name, discard, file_chunks

RATIO_MIN_BYTES = 64 * 1024  # below this a high compression ratio is harmless (text, flat images)
MAX_META_BYTES = 64 * 1024  # a GNU long name / link or a PAX header (names here have at most 320 bytes)
ZIP_ENTRY_BYTES = 46 + 1024  # the largest central-directory entry a capture file needs (name + extras)
BLOCK = 512
_ZERO = bytes(BLOCK)
_META = (b"L", b"K", b"x", b"g", b"X")  # GNU long name / link, PAX local / global, Solaris PAX
_REGULAR = (b"0", b"\0", b"7")
_KNOWN = _REGULAR + (b"1", b"2", b"3", b"4", b"5", b"6", b"S") + _META  # tarfile skips the data of others
_PAX_RECORD = re.compile(rb"(\d+) ([^=]+)=")  # as tarfile parses them, so both see the same sizes


@dataclass(frozen=True)
class Limits:
    """What one archive may unpack to (the service's ``max_archive_*`` and ``max_file_bytes``)."""

    max_bytes: int
    max_ratio: float
    max_members: int
    max_file_bytes: int

    @classmethod
    def of(cls, settings) -> Limits:
        return cls(settings.max_archive_bytes, settings.max_archive_ratio, settings.max_archive_members,
                   settings.max_file_bytes)


class _Tally:
    """Members and bytes of one archive, against its :class:`Limits` (``packed``: its own size)."""

    def __init__(self, display: str, limits: Limits, packed: int):
        self.display, self.limits, self.packed = display, limits, max(packed, 1)
        self.members = 0
        self.total = 0

    def member(self) -> None:
        self.members += 1
        if self.members > self.limits.max_members:
            raise UploadRefused(f"archive {self.display!r} has more than {self.limits.max_members} members "
                                "(folders count; max_archive_members)", status=413)

    def data(self, name: str, size: int, compressed: int | None = None) -> None:
        lim, shown = self.limits, self.display
        self.total += size
        if self.total > lim.max_bytes:
            raise UploadRefused(f"archive {shown!r} unpacks to more than {lim.max_bytes} bytes: refused "
                                "(archive bomb limit)", status=413)
        if compressed is not None and size > lim.max_ratio * max(compressed, 1) and size > RATIO_MIN_BYTES:
            raise UploadRefused(f"archive {shown!r}: member {name!r} expands {size / max(compressed, 1):.0f}x "
                                f"(limit {lim.max_ratio:g}x): refused as an archive bomb", status=413)
        if self.total > lim.max_ratio * self.packed and self.total > RATIO_MIN_BYTES:
            raise UploadRefused(f"archive {shown!r} expands {self.total / self.packed:.0f}x (limit "
                                f"{lim.max_ratio:g}x): refused as an archive bomb", status=413)
        if size > lim.max_file_bytes:
            raise UploadRefused(f"archive {shown!r}: member {name!r} is larger than {lim.max_file_bytes} bytes",
                                status=413)


# ----------------------------------------------------------------------------- raw tar headers


def _tar_stream(path: Path):
    """The decompressed bytes of a tar, tar.gz, tar.bz2 or tar.xz (by its magic bytes)."""
    with open(path, "rb") as fh:
        magic = fh.read(6)
    if magic[:2] == b"\x1f\x8b":
        return gzip.open(path, "rb")
    if magic[:3] == b"BZh":
        return bz2.open(path, "rb")
    if magic == b"\xfd7zXZ\x00":
        return lzma.open(path, "rb")
    return open(path, "rb")


def _number(field: bytes) -> int:
    """A numeric header field: octal text, or GNU base-256 (first byte 0x80); -1 when it is neither."""
    if field[:1] == b"\x80":
        return int.from_bytes(field[1:], "big")
    text = field.split(b"\0", 1)[0].strip()
    try:
        return int(text or b"0", 8)
    except ValueError:
        return -1


def _checksum_ok(block: bytes) -> bool:
    want = _number(block[148:156])
    unsigned = sum(block[:148]) + 256 + sum(block[156:])
    if want == unsigned:
        return True
    return want == unsigned - 256 * sum(1 for b in block[:148] + block[156:] if b > 127)  # signed bytes


def _padded(size: int) -> int:
    return -(-size // BLOCK) * BLOCK


def _skip(fh, n: int) -> None:
    while n > 0:
        got = len(fh.read(min(n, 1 << 20)))
        if not got:
            return
        n -= got


def _pax_size(data: bytes) -> tuple[int | None, bool]:
    """The ``size`` record of a PAX header (None: none), and whether it describes a sparse file."""
    size, sparse, pos = None, False, 0
    while m := _PAX_RECORD.match(data, pos):
        length = int(m.group(1))
        if length == 0:
            break
        key = m.group(2)
        value = data[m.end(2) + 1:m.start(1) + length - 1]
        if key == b"size":
            size = int(value) if value.isdigit() and len(value) <= 18 else 0
        sparse |= key.startswith(b"GNU.sparse")
        pos += length
    return size, sparse


def scan_tar(path: Path, display: str, limits: Limits) -> None:
    """Walk the raw headers of a tar before :mod:`tarfile` reads them (module docstring); raise
    :class:`UploadRefused` at the first header past a limit. Memory: one header at a time."""
    tally = _Tally(display, limits, path.stat().st_size)
    first = True
    local_size = global_size = None
    with _tar_stream(path) as fh:
        while True:
            block = fh.read(BLOCK)
            if block == _ZERO or (not block and not first):
                break  # the end (tarfile stops at the first zero block too)
            if len(block) < BLOCK or not _checksum_ok(block):
                if first:
                    raise UploadRefused(f"{display!r} is neither a zip nor a tar archive: send .zip, .tar or "
                                        ".tar.gz", status=415)
                raise UploadRefused(f"archive {display!r} is damaged (a bad tar header after member "
                                    f"{tally.members}): upload it again")
            first = False
            kind, size = block[156:157], _number(block[124:136])
            if size < 0:
                raise UploadRefused(f"archive {display!r} is damaged (a header's size is not a number)")
            if kind in _META:
                if size > MAX_META_BYTES:
                    what = "GNU long name" if kind in (b"L", b"K") else "PAX header"
                    raise UploadRefused(f"archive {display!r}: a {what} of {size} bytes (at most "
                                        f"{MAX_META_BYTES}): refused", status=413)
                data = fh.read(_padded(size))[:size]
                if kind not in (b"L", b"K"):
                    found, sparse = _pax_size(data)
                    if sparse:
                        raise UploadRefused(f"archive {display!r} holds a sparse file: send plain files")
                    if kind != b"g":
                        local_size = found
                    elif found is not None:
                        global_size = found
                continue
            if kind == b"S":
                raise UploadRefused(f"archive {display!r} holds a sparse file: send plain files")
            tally.member()
            size = next((s for s in (local_size, global_size) if s is not None), size)
            local_size = None
            name = block[:100].split(b"\0", 1)[0]
            regular = kind in _REGULAR and not (kind == b"\0" and name.endswith(b"/"))  # tarfile's rule
            if regular or kind not in _KNOWN:
                tally.data(name.decode("utf-8", "replace"), size)  # tarfile skips this member's data
                _skip(fh, _padded(size))


def zip_directory(path: Path, display: str, limits: Limits) -> None:
    """Refuse a zip whose end-of-central-directory record claims more than ``max_members`` entries or a
    directory larger than they need, before :mod:`zipfile` reads the directory whole."""
    size = path.stat().st_size
    with open(path, "rb") as fh:
        fh.seek(max(0, size - (1 << 16) - 22))
        tail = fh.read()
    at = tail.rfind(b"PK\x05\x06")
    if at < 0 or len(tail) < at + 22:
        return  # zipfile says what is wrong
    entries, cd_size = struct.unpack("<HI", tail[at + 10:at + 16])
    z64 = tail.rfind(b"PK\x06\x06", 0, at)
    if z64 >= 0 and len(tail) >= z64 + 56:
        entries, cd_size = struct.unpack("<QQ", tail[z64 + 32:z64 + 48])
    if entries > limits.max_members or cd_size > ZIP_ENTRY_BYTES * limits.max_members:
        raise UploadRefused(f"archive {display!r} has more than {limits.max_members} members (folders count; "
                            "max_archive_members)", status=413)


# ----------------------------------------------------------------------------------- unpacking


def _member_name(raw: str, archive: str) -> PurePosixPath:
    if raw.startswith(("/", "\\")) or re.match(r"^[A-Za-z]:", raw):
        raise UploadRefused(f"archive {archive!r}: member {raw!r} has an absolute path: refuse to extract it")
    parts = PurePosixPath(raw.replace("\\", "/")).parts
    if any(p == ".." for p in parts):
        raise UploadRefused(f"archive {archive!r}: member {raw!r} climbs out with '..': refuse to extract it")
    return PurePosixPath(*[p for p in parts if p not in ("", ".")])


@dataclass(frozen=True)
class _Member:
    path: PurePosixPath
    size: int
    handle: object


def _strip_top(members: list[_Member], archive: str) -> list[tuple[str, _Member]]:
    """Members must be flat, or all inside one top folder (which is stripped)."""
    if not members:
        raise UploadRefused(f"archive {archive!r} holds no files")
    tops = {m.path.parts[0] for m in members if len(m.path.parts) > 1}
    depth = {len(m.path.parts) for m in members}
    if depth == {1}:
        named = [(m.path.parts[0], m) for m in members]
    elif depth == {2} and len(tops) == 1:
        named = [(m.path.parts[1], m) for m in members]
    else:
        raise UploadRefused(
            f"archive {archive!r} has nested folders: put one capture set's files at the top (or in one folder)"
        )
    for name, _ in named:
        check_file_name(name)
    return named


def _zip_members(zf: zipfile.ZipFile, display: str, tally: _Tally) -> list[_Member]:
    members = []
    for info in zf.infolist():
        tally.member()
        path = _member_name(info.filename, display)
        mode = info.external_attr >> 16
        if stat.S_ISLNK(mode):
            raise UploadRefused(f"archive {display!r}: member {info.filename!r} is a link: refused")
        if info.is_dir() or not path.parts:
            continue
        if stat.S_IFMT(mode) and not stat.S_ISREG(mode):
            raise UploadRefused(f"archive {display!r}: member {info.filename!r} is not a regular file")
        tally.data(str(path), info.file_size, info.compress_size)
        members.append(_Member(path, info.file_size, info))
    return members


def _tar_members(tf: tarfile.TarFile, display: str, tally: _Tally) -> list[_Member]:
    members = []
    for info in tf:
        tally.member()
        path = _member_name(info.name, display)
        if info.issym() or info.islnk():
            raise UploadRefused(f"archive {display!r}: member {info.name!r} is a link: refused")
        if info.isdir() or not path.parts:
            continue
        if not info.isfile():
            raise UploadRefused(f"archive {display!r}: member {info.name!r} is not a regular file")
        tally.data(str(path), info.size)
        members.append(_Member(path, info.size, info))
    return members


def stage_archive(storage: Storage, archive: Path, display: str, limits: Limits) -> list[StoredFile]:
    """Check and extract a zip or tar archive into staged files; refuse links, traversal and bombs.

    Sizes are checked from the headers before anything is extracted (total, ratio to the archive's
    own size, member count) and again while extracting, so a lying header cannot pass either.
    """
    tally = _Tally(display, limits, archive.stat().st_size)
    staged: list[StoredFile] = []
    try:
        if zipfile.is_zipfile(archive):
            zip_directory(archive, display, limits)
            with zipfile.ZipFile(archive) as zf:
                for name, m in _strip_top(_zip_members(zf, display, tally), display):
                    with zf.open(m.handle) as fh:
                        staged.append(storage.stage_stream(name, _bounded(fh, m.size, display, name),
                                                           max_bytes=limits.max_file_bytes))
        else:
            scan_tar(archive, display, limits)
            with tarfile.open(archive, mode="r:*") as tf:
                for name, m in _strip_top(_tar_members(tf, display, tally), display):
                    staged.append(storage.stage_stream(name, _bounded(tf.extractfile(m.handle), m.size, display,
                                                                      name), max_bytes=limits.max_file_bytes))
        names = [s.name for s in staged]
        if len(set(names)) != len(names):
            raise UploadRefused(f"archive {display!r} holds the same file name twice")
    except (zipfile.BadZipFile, tarfile.TarError, EOFError, OSError, lzma.LZMAError, zlib.error) as exc:
        discard(staged)
        raise UploadRefused(f"archive {display!r} is damaged ({exc}): upload it again") from None
    except BaseException:
        discard(staged)
        raise
    return staged


def _bounded(fh, declared: int, display: str, name: str) -> Iterator[bytes]:
    """Read a member, refusing if it yields more bytes than its header declared."""
    seen = 0
    for chunk in file_chunks(fh):
        seen += len(chunk)
        if seen > declared:
            raise UploadRefused(f"archive {display!r}: member {name!r} is larger than its header says: refused",
                                status=413)
        yield chunk

"""The policy store's write-ahead log: the files that make every acknowledged learn survive a crash of the store
(policy_store.service says when a learn is acknowledged; docs/failures.md, "Durable store", how the store uses
them). A snapshot directory holds the field snapshots `<field>.field` (CognitiveField.to_bytes) and log files
`store.<generation>.wal`, the generation growing by one at every snapshot; a log is MAGIC, a header frame
(`WalWriter.start`) and one frame (`frame`) per write of the store (`WalWriter`). `read_log` tells a torn tail
from corruption, `replay_entries` which entries rebuild each field. Pure: files, msgpack and checksums, no Zenoh.
"""

from __future__ import annotations

import errno
import hashlib
import os
import re
import struct
import zlib
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgpack
import numpy as np

MAGIC = b"FNETWAL\n"
FORMAT = "falconet.store_wal"
VERSION = 1
LEARN, CREATE = 0, 1
_HEAD = struct.Struct("<II")  # length, crc32(payload)
_HCRC = struct.Struct("<I")  # crc32 of the _HEAD bytes
FRAME_HEADER = _HEAD.size + _HCRC.size
_FILE = re.compile(r"store\.(\d+)\.wal")

Entry = (
    tuple  # (LEARN, field, action, q, state bytes[, source, number]) or (CREATE, field, state_dim, n_actions, params)
)


class WalError(ValueError):
    """A log file is corrupt, or the logs do not continue the snapshots; the message names file and offset."""


def log_path(directory: str | Path, generation: int) -> Path:
    return Path(directory) / f"store.{generation:08d}.wal"


def log_files(directory: str | Path) -> list[tuple[int, Path]]:
    """(generation, path) of every log file in `directory`, oldest first."""
    found = []
    for path in Path(directory).glob("store.*.wal"):
        m = _FILE.fullmatch(path.name)
        if m:
            found.append((int(m.group(1)), path))
    return sorted(found)


def snapshot_hash(blob: bytes) -> str:
    """The SHA-256 (hex) that a log's base records for a snapshot file's bytes."""
    return hashlib.sha256(blob).hexdigest()


def frame(payload: bytes) -> bytes:
    """One frame, little-endian: length u32 | crc32(payload) u32 | crc32(the 8 bytes before) u32 | payload.

    The header's own checksum makes the length trustworthy, so a frame cut short by the end of its file can be
    told from a corrupt one (`read_frames`).
    """
    head = _HEAD.pack(len(payload), zlib.crc32(payload))
    return head + _HCRC.pack(zlib.crc32(head)) + payload


def read_frames(data: bytes, path: str | Path, start: int = 0) -> tuple[list[tuple[int, bytes]], str | None]:
    """The frames of `data` from byte `start`: ([(offset, payload)], torn), torn saying why the last frame was
    dropped (None: the data ends on a frame boundary). Raises WalError on a checksum mismatch."""
    frames: list[tuple[int, bytes]] = []
    off, end = start, len(data)
    while off < end:
        if end - off < FRAME_HEADER:
            return frames, f"frame at byte offset {off} cut short ({end - off} of its {FRAME_HEADER} header bytes)"
        head = data[off : off + _HEAD.size]
        length, crc = _HEAD.unpack(head)
        if zlib.crc32(head) != _HCRC.unpack_from(data, off + _HEAD.size)[0]:
            raise WalError(f"write-ahead log {path}: byte offset {off}: frame header checksum mismatch (corrupt)")
        body = off + FRAME_HEADER
        if end - body < length:
            return frames, f"frame at byte offset {off} cut short ({end - body} of its {length} payload bytes)"
        payload = data[body : body + length]
        if zlib.crc32(payload) != crc:
            raise WalError(f"write-ahead log {path}: byte offset {off}: frame payload checksum mismatch (corrupt)")
        frames.append((off, payload))
        off = body + length
    return frames, None


@dataclass
class LogFile:
    """One log file as read back (read_log)."""

    path: Path
    generation: int
    header: bool = True  # False: the file was cut inside its header (it holds nothing)
    base: dict[str, str] = field(default_factory=dict)
    applied: dict[str, int] = field(default_factory=dict)  # source -> its last learn applied when the log began
    batches: list[tuple[int, list[Entry]]] = field(default_factory=list)  # (byte offset, entries) per write
    torn: str | None = None  # why the tail was dropped (None: nothing was)

    @property
    def fields(self) -> set[str]:
        """Fields with entries in this file."""
        return {e[1] for _, entries in self.batches for e in entries}


def read_log(path: str | Path, generation: int) -> LogFile:
    """Read and check one log file; raises WalError naming file and byte offset.

    A frame cut short by the end of its file is a torn tail (the crash interrupted that write): it is dropped
    and reported (LogFile.torn). It was never acknowledged, because the store replies only after the write
    returned. A file cut inside its header frame holds nothing (LogFile.header is False). Anything else (a bad
    magic, a checksum mismatch, a header or entry that does not decode) is corruption and raises WalError, and
    the store refuses to start. A zero-filled tail, which a power loss can leave on some file systems, counts as
    corruption too: truncating the file at the offset named (dropping what follows) is the operator's decision.
    """
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise WalError(f"write-ahead log {path}: cannot read: {exc}") from None
    where = f"write-ahead log {path}"
    if not data.startswith(MAGIC):
        if MAGIC.startswith(data):
            return LogFile(path, generation, header=False, torn=f"file cut inside its magic ({len(data)} bytes)")
        raise WalError(f"{where}: byte offset 0: not a falconet write-ahead log (bad magic)")
    frames, torn = read_frames(data, path, len(MAGIC))
    if not frames:
        return LogFile(path, generation, header=False, torn=torn or "file ends after its magic (no header)")
    (off, head), body = frames[0], frames[1:]
    header = _unpack(head, where, off, "header")
    if not isinstance(header, dict) or header.get("format") != FORMAT:
        raise WalError(f"{where}: byte offset {off}: not a falconet write-ahead log header")
    if header.get("version") != VERSION:
        raise WalError(
            f"{where}: byte offset {off}: unsupported log version {header.get('version')!r} "
            f"(this build reads version {VERSION})"
        )
    base = header.get("base")
    if (
        header.get("generation") != generation
        or not isinstance(base, dict)
        or not all(isinstance(k, str) and isinstance(v, str) for k, v in base.items())
    ):
        raise WalError(
            f"{where}: byte offset {off}: malformed header (generation {header.get('generation')!r} "
            f"for a file of generation {generation}, base {base!r})"
        )
    applied = header.get("applied", {})
    if not isinstance(applied, dict) or not all(
        isinstance(k, str) and isinstance(v, int) and not isinstance(v, bool) and v >= 0 for k, v in applied.items()
    ):
        raise WalError(f"{where}: byte offset {off}: malformed header (applied {applied!r:.120})")
    batches = [(off, [_entry(e, where, off) for e in _entries(payload, where, off)]) for off, payload in body]
    return LogFile(path, generation, True, base, applied, batches, torn)


def applied_sources(logs: list[LogFile]) -> dict[str, int]:
    """source -> the number of its last learn in the logs (each log's header, then its numbered entries)."""
    applied: dict[str, int] = {}
    for lf in logs:
        applied.update(lf.applied)
        for _, entries in lf.batches:
            for e in entries:
                if e[0] == LEARN and len(e) == 7:
                    applied[e[5]] = max(applied.get(e[5], 0), e[6])
    return applied


def list_logs(directory: str | Path) -> list[LogFile]:
    """Every log file of `directory`, read and checked, oldest first."""
    return [read_log(path, gen) for gen, path in log_files(directory)]


def replay_entries(logs: list[LogFile], snapshots: Mapping[str, str]) -> list[tuple[LogFile, int, Entry]]:
    """The entries to apply on top of the snapshots, in order, as (file, byte offset, entry).

    A field is its snapshot (or nothing, without one) plus its entries in the newest log whose base names that
    exact snapshot (without a snapshot: whose base does not name the field) and in every later log, in order.
    Because CognitiveField.learn is deterministic, this rebuilds exactly the weights the store had.

    The store's rotation (under its handling lock) serialises the changed fields, starts the log of the next
    generation with their hashes in its base, replaces each snapshot atomically (write_atomic), then deletes the
    older logs. The link between a snapshot and the log that continues it is the snapshot's own hash, kept in
    the log, so the snapshot format stays CognitiveField's and a crash between any two of these steps is
    recoverable: a snapshot not yet replaced still matches the older log (still there), a replaced one the new
    log.

    `snapshots` maps each loaded field to snapshot_hash of its file. A field whose entries no log continues from
    its snapshot (e.g. a snapshot copied in by hand) raises WalError: an error, never a guess.
    """
    start = {}
    for name in sorted(set().union(*(lf.fields for lf in logs))):
        target = snapshots.get(name)
        matches = [i for i, lf in enumerate(logs) if lf.header and lf.base.get(name) == target]
        if not matches:
            state = f"its snapshot (SHA-256 {target})" if target else "no snapshot (the snapshot file is missing)"
            raise WalError(
                f"write-ahead logs {', '.join(str(lf.path) for lf in logs)} hold learns of field "
                f"{name!r} but none continues from {state}; refusing to guess which are in the snapshot"
            )
        start[name] = max(matches)
    return [
        (lf, off, e) for i, lf in enumerate(logs) for off, entries in lf.batches for e in entries if i >= start[e[1]]
    ]


def remove_logs(directory: str | Path, below: int) -> list[Path]:
    """Delete the log files of generations < `below`; returns them (a file that cannot be removed is kept:
    recovery skips what a snapshot already holds)."""
    removed = []
    for gen, path in log_files(directory):
        if gen < below:
            try:
                path.unlink()
            except FileNotFoundError:
                pass
            except OSError:
                continue
            removed.append(path)
    return removed


def fsync_dir(directory: str | Path) -> None:
    """Make the directory's entries (created, renamed files) durable."""
    fd = os.open(directory, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def free_space(path: str | Path) -> str:
    """What is left on the file system of `path` (a directory or a file in one), e.g. "4.0 KiB free of 1.0 MiB
    on the file system of DIR", for the message of a write that failed."""
    directory = Path(path) if Path(path).is_dir() else Path(path).parent
    try:
        st = os.statvfs(directory)
    except OSError as exc:
        return f"free space of {directory} unknown ({exc.strerror or exc})"
    return f"{_size(st.f_bavail * st.f_frsize)} free of {_size(st.f_blocks * st.f_frsize)} on the file system of {directory}"


def _size(n: int) -> str:
    if n < 1024:
        return f"{n} bytes"
    value = n / 1024
    for unit in ("KiB", "MiB"):
        if value < 1024:
            return f"{value:.1f} {unit}"
        value /= 1024
    return f"{value:.1f} GiB"


def write_failed(exc: OSError, path: str | Path) -> OSError:
    """`exc` (a failed write to `path`) as an OSError of the same errno whose message names the path and, for
    a full disk or quota, the free space."""
    what = exc.strerror or str(exc)
    if exc.errno in (errno.ENOSPC, errno.EDQUOT):
        what += f"; {free_space(path)}"
    return OSError(exc.errno, what, str(path))


def write_atomic(path: str | Path, blob: bytes) -> None:
    """Replace `path` by `blob` atomically: a temporary file, fsync, os.replace, fsync of the directory. When a
    step fails (a full disk) the temporary file is removed and `path` is left as it was; the OSError names the
    file and the free space (write_failed)."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp")
    try:
        with open(tmp, "wb") as fh:
            fh.write(blob)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise write_failed(exc, path) from None
    fsync_dir(path.parent)


class WalWriter:
    """Appends to one log file: `learn` and `create_field` buffer entries, `commit` writes the buffer as one frame
    with one os.write (then fdatasync with `fsync`). A write that fails (a full disk) is cut off again: the file
    is truncated to the frames before it, so it never ends in a torn frame that a later frame would follow, and
    the writer refuses further commits (its entries were never acknowledged). Should the truncation fail too,
    the torn frame stays the file's last, which read_log drops.

    A frame's payload is a msgpack list of entries, oldest first, each [0, field, action, q, state] (a learn;
    state as raw little-endian float64; [0, field, action, q, state, source, number] for a numbered one) or [1, field, state_dim, n_actions, params] (a field created, with its
    FieldParams.to_dict()). Durability: the store commits before it replies, and what one os.write handed to
    the operating system's page cache survives a killed process (even kill -9); only an OS crash or a power loss
    can lose it, which `fsync=True` guards against too. Log headers (and snapshots) are always fsynced, file and
    directory.
    """

    def __init__(self, path: Path, fd: int, fsync: bool) -> None:
        self.path, self._fd, self.fsync = path, fd, fsync
        self._pending: list[list] = []
        self._broken: OSError | None = None
        self._size = os.fstat(fd).st_size  # bytes of whole frames in the file

    @classmethod
    def start(
        cls,
        directory: str | Path,
        generation: int,
        base: Mapping[str, str],
        fsync: bool = False,
        applied: Mapping[str, int] | None = None,
    ) -> WalWriter:
        """A new log file of `generation` (it must not exist) with its header, fsynced with its directory.

        The header is msgpack {"format", "version", "generation", "base", "applied"}: `base` maps every field
        that exists when the log starts to the SHA-256 (hex, snapshot_hash) of the snapshot file that holds it at
        that moment; `applied` maps each learn source to the number of its last learn applied so far.
        """
        path = log_path(directory, generation)
        header = msgpack.packb(
            {
                "format": FORMAT,
                "version": VERSION,
                "generation": int(generation),
                "base": dict(base),
                "applied": dict(applied or {}),
            },
            use_bin_type=True,
        )
        try:
            fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_APPEND, 0o644)
        except OSError as exc:
            raise write_failed(exc, path) from None
        try:
            _write_all(fd, MAGIC + frame(header))
            os.fsync(fd)
            fsync_dir(path.parent)
        except BaseException as exc:
            os.close(fd)
            path.unlink(missing_ok=True)  # else the next rotation would find it in its way
            if isinstance(exc, OSError):
                raise write_failed(exc, path) from None
            raise
        return cls(path, fd, fsync)

    @property
    def pending(self) -> bool:
        """True while entries wait for `commit`."""
        return bool(self._pending)

    def learn(self, name: str, state: np.ndarray, action: int, q: float, source: str = "", number: int = 0) -> None:
        """Buffer a learn (state: float64 vector in [0, 1], as the field learned it); a numbered one (of a learn
        batch: `source`, `number`) keeps both, so a restarted store knows which learns it already has."""
        entry = [LEARN, name, int(action), float(q), np.asarray(state, "<f8").tobytes()]
        self._pending.append([*entry, source, int(number)] if source else entry)

    def create_field(self, name: str, state_dim: int, n_actions: int, params: dict[str, Any]) -> None:
        """Buffer the creation of a field (params: FieldParams.to_dict())."""
        self._pending.append([CREATE, name, int(state_dim), int(n_actions), params])

    def commit(self) -> int:
        """Write the buffered entries as one frame; returns the bytes written (0: nothing was buffered)."""
        if self._broken is not None:
            raise OSError(f"{self.path}: an earlier write failed ({self._broken})")
        if not self._pending:
            return 0
        entries, self._pending = self._pending, []
        data = frame(msgpack.packb(entries, use_bin_type=True))
        try:
            _write_all(self._fd, data)
            if self.fsync:
                os.fdatasync(self._fd)
        except OSError as exc:
            self._broken = write_failed(exc, self.path)
            try:
                os.ftruncate(self._fd, self._size)  # the frames before this one stay whole and last
            except OSError:
                pass
            raise self._broken from None
        self._size += len(data)
        return len(data)

    def close(self) -> None:
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1


def _write_all(fd: int, data: bytes) -> None:
    view = memoryview(data)
    while view:
        view = view[os.write(fd, view) :]


def _unpack(payload: bytes, where: str, off: int, what: str) -> Any:
    try:
        return msgpack.unpackb(payload, raw=False)
    except Exception as exc:  # msgpack raises several unrelated types on garbage
        raise WalError(f"{where}: byte offset {off}: {what} is not valid msgpack ({type(exc).__name__})") from None


def _entries(payload: bytes, where: str, off: int) -> Iterable[Any]:
    entries = _unpack(payload, where, off, "frame")
    if not isinstance(entries, list):
        raise WalError(f"{where}: byte offset {off}: a frame must hold a list of entries, got {type(entries).__name__}")
    return entries


def _entry(e: Any, where: str, off: int) -> Entry:
    """A checked entry as a tuple (layout: WalWriter); raises WalError naming what is wrong."""

    def bad(problem: str) -> WalError:
        return WalError(f"{where}: byte offset {off}: malformed entry {e!r:.120}: {problem}")

    def count(v: Any, low: int) -> bool:
        return isinstance(v, int) and not isinstance(v, bool) and v >= low

    numbered = isinstance(e, list) and len(e) == 7 and e[0] == LEARN
    if not (isinstance(e, list) and (len(e) == 5 or numbered) and e[0] in (LEARN, CREATE) and isinstance(e[1], str)):
        raise bad("expected [kind 0|1, field, ...] of 5 items (7 for a numbered learn)")
    if numbered:
        if not (isinstance(e[5], str) and e[5] and count(e[6], 1)):
            raise bad("a numbered learn needs a source name and a number >= 1")
        return (*_entry(e[:5], where, off), e[5], e[6])
    if e[0] == LEARN:
        _, name, action, q, state = e
        if not count(action, 0):
            raise bad("action must be an int >= 0")
        if not (isinstance(q, float) and 0.0 <= q <= 1.0):
            raise bad("q must be a float in [0, 1]")
        if not (isinstance(state, bytes) and state and len(state) % 8 == 0):
            raise bad("state must be float64 bytes")
        return LEARN, name, action, q, state
    _, name, state_dim, n_actions, params = e
    if not (count(state_dim, 1) and count(n_actions, 1) and isinstance(params, dict)):
        raise bad("expected state_dim >= 1, n_actions >= 1 and a params map")
    return CREATE, name, state_dim, n_actions, params


__all__ = [
    "WalError",
    "WalWriter",
    "LogFile",
    "read_log",
    "list_logs",
    "log_files",
    "log_path",
    "replay_entries",
    "applied_sources",
    "remove_logs",
    "write_atomic",
    "write_failed",
    "free_space",
    "fsync_dir",
    "snapshot_hash",
    "frame",
    "read_frames",
    "MAGIC",
    "LEARN",
    "CREATE",
]

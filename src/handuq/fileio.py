"""Atomic file writes, the one output-path policy, and the one JSON and YAML reader and writer.

A write goes to a temporary file beside the target, then is renamed over it: a crash or an
error part-way leaves either the old file or none, never a half-written one; the temporary file
is removed on every exception, :class:`BaseException` included (a stop signal raises one,
:class:`handuq.signals.Stopped`). Every write passes :func:`check_output_path`: a target is a
regular file or nothing (never a device, a link, a folder), outside ``/dev``, ``/proc`` and
``/sys``. :func:`check_writable_folder` and :func:`check_writable_file` apply it, and refuse an
unwritable output, before a command starts its work. An output folder has one writer at a
time: :func:`hold_folder` locks it for a command's whole run.

Everything written as JSON or ``.npz`` is checked finite first (:func:`check_finite`, naming
the value). Every JSON and YAML file is read within bounds: its size, its nesting depth, and
no key twice in one mapping (:func:`read_json`, :func:`read_yaml`). Every file a command reads
is opened by :func:`open_regular_file` (a FIFO, a device or a socket is refused without
blocking), with a size bound by :func:`open_bounded`; ``.npy`` and ``.npz`` inputs by
:func:`read_npy` and :func:`open_npz`, which refuse an array header claiming more bytes than
are stored before numpy allocates the array.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import gc
import hashlib
import json
import math
import os
import stat
import tempfile
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import IO, Any

import numpy as np
import orjson
import yaml

from handuq.errors import InputError

__all__ = [
    "npy_header",
    "CONFIG_BYTES",
    "DATA_BYTES",
    "MAX_DEPTH",
    "MAX_YAML_VALUES",
    "SMALL_BYTES",
    "RepeatedKey",
    "atomic_open",
    "atomic_path",
    "check_finite",
    "check_output_path",
    "check_writable_file",
    "check_writable_folder",
    "hold_folder",
    "json_bytes",
    "lock_file",
    "open_bounded",
    "open_npz",
    "open_regular_file",
    "parse_yaml",
    "read_json",
    "read_npy",
    "read_yaml",
    "sha256_file",
    "unique_keys",
    "write_json",
    "write_npz",
    "write_together",
]

SMALL_BYTES = 16 * 2**20  # boxes, settings, manifests
CONFIG_BYTES = 2**20  # a run config is a few kB; YAML parses at about 1 MB/s
DATA_BYTES = 8 * 2**30  # data files: FreiHAND's largest JSON (training_verts) is 1.4 GB
MAX_DEPTH = 32  # handuq's files nest 5 deep at most; FreiHAND's arrays 3
MAX_YAML_VALUES = 10**6  # a 1 MiB config holds fewer; aliases may not expand beyond it
_SYSTEM_FOLDERS = (Path("/dev"), Path("/proc"), Path("/sys"))
_SCRATCH_FOLDERS = (Path("/dev/shm"),)  # a memory-backed folder for files, not a device


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _temporary_beside(target: Path) -> Path:
    """A new empty temporary file in ``target``'s folder (made if missing), with the usual
    permissions, after :func:`check_output_path` of ``target``."""
    check_output_path(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
    try:
        os.close(fd)
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600; give the usual permissions
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return Path(tmp)


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike[str]) -> Iterator[Path]:
    """Yield a temporary path in the target's folder; rename it onto ``path`` on success.

    An :class:`OSError` without a file name (a full disk while writing, say) is re-raised
    naming ``path``, so that the one-line error of the CLI says which file failed.
    """
    target = Path(path)
    tmp_path = _temporary_beside(target)
    try:  # from here on every exit, a signal's included, removes the temporary file
        yield tmp_path
        os.replace(tmp_path, target)
    except OSError as error:
        if error.filename is not None:
            raise
        raise OSError(error.errno, error.strerror or str(error), str(target)) from error
    finally:
        tmp_path.unlink(missing_ok=True)


@contextlib.contextmanager
def atomic_open(path: str | os.PathLike[str], mode: str = "w") -> Iterator[IO[Any]]:
    """Open a temporary file for writing that replaces ``path`` when the block succeeds."""
    with atomic_path(path) as tmp, open(tmp, mode) as handle:
        yield handle
        handle.flush()
        os.fsync(handle.fileno())


def write_together(files: Mapping[str | os.PathLike[str], bytes]) -> None:
    """Write ``files[path]`` to each ``path`` as one set: all of them, or none.

    Each goes to a temporary file beside its target first (written and synced); only once all
    are written are they renamed onto their targets, in the order given. A failure while
    writing (a full disk, an unwritable target, a signal) removes every temporary file and
    leaves the targets as they were; one while renaming removes the targets already renamed as
    well. Every target passes :func:`check_output_path`; an :class:`OSError` is re-raised
    naming the target it was writing (``PATH: problem``, one line).
    """
    staged: list[tuple[Path, Path]] = []
    renamed: list[Path] = []
    target = Path()
    try:
        for path, data in files.items():
            target = Path(path)
            tmp = _temporary_beside(target)
            staged.append((tmp, target))
            with open(tmp, "wb") as handle:
                handle.write(data)
                handle.flush()
                os.fsync(handle.fileno())
        for tmp, target in staged:  # ``target``: the file a failed rename names
            os.replace(tmp, target)
            renamed.append(target)
    except BaseException as error:
        for done in renamed:
            done.unlink(missing_ok=True)
        if isinstance(error, OSError):
            raise OSError(error.errno, error.strerror or str(error), str(target)) from error
        raise
    finally:
        for tmp, _ in staged:
            tmp.unlink(missing_ok=True)


def read_json(path: str | os.PathLike[str], max_bytes: int = DATA_BYTES) -> Any:
    """Parse a JSON file within bounds; a missing, unreadable, oversized, too deeply nested or
    malformed file, or one with a key twice in one object, raises :class:`InputError` naming it.

    The cheap checks come first: the size from the file system (``max_bytes``), then the
    nesting depth (:data:`MAX_DEPTH`) from a scan of the bytes, then the parse. A file without
    objects (FreiHAND's arrays) is parsed by orjson, with the garbage collector paused; one
    with objects by Python's :mod:`json`, which reports a repeated key. ``NaN`` and
    ``Infinity`` (which :mod:`json` writes, orjson does not read) are read as such, so that a
    later finiteness check can name the sample.
    """
    path = Path(path)
    data = _read_bounded(path, max_bytes)
    structure = _structure(data)
    depth = _depth(structure)
    if depth > MAX_DEPTH:
        raise InputError(path, f"nested {depth} levels deep, more than the {MAX_DEPTH} allowed")
    with _no_garbage_collection():
        try:
            if b"{" in structure:
                return json.loads(data, object_pairs_hook=unique_keys)
            try:
                return orjson.loads(data)
            except orjson.JSONDecodeError:
                return json.loads(data)  # NaN or Infinity, else the error below
        except (json.JSONDecodeError, UnicodeDecodeError) as error:
            raise InputError(path, f"malformed or truncated JSON ({error})") from None
        except RepeatedKey as error:
            raise InputError(path, f"the key {error.key!r} appears twice in one object") from None


def _read_bounded(path: Path, max_bytes: int) -> bytes:
    """The bytes of the regular file ``path`` (:func:`open_regular_file`), refused (naming it)
    when over ``max_bytes``, before reading them."""
    with open_bounded(path, max_bytes) as handle:
        try:
            return handle.read()
        except OSError as error:
            raise InputError(path, f"cannot read: {error.strerror}") from None


_FILE_KINDS = (
    (stat.S_ISDIR, "a folder"),
    (stat.S_ISFIFO, "a FIFO"),
    (stat.S_ISSOCK, "a socket"),
    (stat.S_ISCHR, "a character device"),
    (stat.S_ISBLK, "a block device"),
)


def sha256_file(path: str | os.PathLike[str]) -> str:
    """The SHA-256 (hex) of a file's bytes, read in 1 MiB chunks; an unreadable file raises
    :class:`InputError` naming it (anything but a regular file too)."""
    digest = hashlib.sha256()
    try:
        with open_regular_file(path) as handle:
            for chunk in iter(lambda: handle.read(1 << 20), b""):
                digest.update(chunk)
    except OSError as error:
        raise InputError(path, f"cannot read: {error.strerror}") from None
    return digest.hexdigest()


def open_regular_file(path: str | os.PathLike[str]) -> IO[bytes]:
    """Open ``path`` for reading in binary mode if it is a regular file (symbolic links
    followed); anything else raises :class:`InputError` naming it. A FIFO is refused without
    blocking (it is opened non-blocking, then checked)."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK)
    except FileNotFoundError:
        if os.path.islink(path):
            raise InputError(path, f"dangling symbolic link (to {os.readlink(path)})") from None
        raise InputError(path, "file not found") from None
    except OSError as error:
        if error.errno == errno.ELOOP:
            raise InputError(path, "symbolic link loop") from None
        with contextlib.suppress(OSError):  # a socket cannot be opened: name what it is
            _refuse_other_kind(path, os.stat(path).st_mode)
        raise InputError(path, f"cannot open ({error.strerror})") from None
    mode = os.fstat(fd).st_mode
    if not stat.S_ISREG(mode):
        os.close(fd)
        _refuse_other_kind(path, mode)
    os.set_blocking(fd, True)
    return os.fdopen(fd, "rb")


def open_bounded(path: str | os.PathLike[str], max_bytes: int) -> IO[bytes]:
    """:func:`open_regular_file`, refused (:class:`InputError` naming ``path``) when the file
    holds more than ``max_bytes`` bytes, before any is read."""
    handle = open_regular_file(path)
    size = os.fstat(handle.fileno()).st_size
    if size > max_bytes:
        handle.close()
        raise InputError(path, f"{size} bytes, more than the {max_bytes} this file may hold")
    return handle


def read_npy(path: str | os.PathLike[str], max_bytes: int) -> np.ndarray:
    """The array of the ``.npy`` file ``path`` (no pickle), read through :func:`open_bounded`;
    a header claiming more bytes than the file holds raises :class:`InputError` naming it
    before anything is allocated. A broken file raises numpy's ``ValueError`` or ``OSError``,
    for the caller to name."""
    with open_bounded(path, max_bytes) as handle:
        _check_claim(handle, os.fstat(handle.fileno()).st_size, path, "the array")
        handle.seek(0)
        return np.load(handle, allow_pickle=False)


@contextlib.contextmanager
def open_npz(path: str | os.PathLike[str], max_bytes: int) -> Iterator[Any]:
    """The ``.npz`` archive ``path`` opened by ``np.load`` (no pickle) through
    :func:`open_bounded`, once every member's header is checked: a member claiming more bytes
    than the archive stores for it, or than ``max_bytes``, raises :class:`InputError` naming
    ``path`` before any array is allocated. A broken archive raises ``ValueError``,
    ``OSError``, ``EOFError`` or ``zipfile.BadZipFile``, for the caller to name."""
    with open_bounded(path, max_bytes) as handle:
        if handle.read(2) != b"PK":  # np.load would read anything else as a .npy or a pickle
            raise ValueError("not an .npz archive (a zip file)")
        handle.seek(0)
        with np.load(handle, allow_pickle=False) as archive:
            for info in archive.zip.infolist():
                if info.file_size > max_bytes:
                    raise InputError(
                        path,
                        f"{info.filename}: claims {info.file_size} bytes, more than the "
                        f"{max_bytes} this file may hold",
                    )
                with archive.zip.open(info) as stream:
                    _check_claim(stream, info.file_size, path, info.filename)
            yield archive


def npy_header(stream: IO[bytes], what: str) -> tuple[tuple[int, ...], np.dtype]:
    """``(shape, dtype)`` from the ``.npy`` header at the start of ``stream`` (nothing else is
    read); ``ValueError`` naming ``what`` for a format version numpy cannot read."""
    version = np.lib.format.read_magic(stream)
    if version == (1, 0):
        shape, _, dtype = np.lib.format.read_array_header_1_0(stream)
    elif version == (2, 0):
        shape, _, dtype = np.lib.format.read_array_header_2_0(stream)
    else:
        raise ValueError(f"{what}: .npy format version {version} not supported")
    return shape, dtype


def _check_claim(stream: IO[bytes], stored: int, path: str | os.PathLike[str], what: str) -> None:
    """Refuse a ``.npy`` header (at the start of ``stream``) whose shape and dtype claim more
    than the ``stored`` bytes of its file or member."""
    shape, dtype = npy_header(stream, what)
    claimed = math.prod(shape) * dtype.itemsize
    if claimed > stored:
        raise InputError(
            path,
            f"{what}: its header claims shape {shape} of {dtype} ({claimed:.3g} bytes), more "
            f"than the {stored} bytes stored",
        )


def _refuse_other_kind(path: str | os.PathLike[str], mode: int) -> None:
    """Raise :class:`InputError` naming ``path`` and its kind unless ``mode`` is a regular
    file's."""
    if not stat.S_ISREG(mode):
        kind = next((name for test, name in _FILE_KINDS if test(mode)), "something else")
        raise InputError(path, f"is {kind}, not a regular file")


def _structure(data: bytes) -> bytes:
    """The brackets of a JSON text outside its strings, in order (C-speed byte operations)."""
    if b"\\" in data:  # escapes only occur in strings: drop escaped backslashes and quotes
        data = data.replace(b"\\\\", b"").replace(b'\\"', b"")
    kept = data.translate(None, _NOT_STRUCTURE)
    return b"".join(kept.split(b'"')[::2]) if b'"' in kept else kept


_NOT_STRUCTURE = bytes(b for b in range(256) if b not in b'[]{}"')


def _depth(structure: bytes) -> int:
    """The deepest nesting of a string of brackets (0 without any)."""
    if not structure:
        return 0
    codes = np.frombuffer(structure, dtype=np.uint8)
    opens = ((codes == ord("[")) | (codes == ord("{"))).view(np.int8)
    return int(np.cumsum(2 * opens - 1, dtype=np.int32).max())


class RepeatedKey(Exception):
    """A key that stands twice in one JSON object (``key``), raised by :func:`unique_keys`."""

    def __init__(self, key: str) -> None:
        super().__init__(key)
        self.key = key


def unique_keys(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    """``json.loads``'s ``object_pairs_hook`` refusing a key twice in one object
    (:class:`RepeatedKey` names the first key seen again)."""
    result = dict(pairs)
    if len(result) != len(pairs):
        seen: set[str] = set()
        raise RepeatedKey(next(k for k, _ in pairs if k in seen or seen.add(k)))
    return result


def read_yaml(path: str | os.PathLike[str], max_bytes: int = CONFIG_BYTES) -> Any:
    """Parse a YAML file of plain values within bounds (:func:`parse_yaml`); any problem, a
    non-UTF-8 byte included, raises :class:`InputError` naming the file and the line."""
    path = Path(path)
    data = _read_bounded(path, max_bytes)
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as error:
        raise InputError(path, f"not UTF-8 text (byte {error.start})") from None
    return parse_yaml(text, path)


def parse_yaml(text: str, source: str | os.PathLike[str] | None = None) -> Any:
    """Parse YAML text of plain values: mappings, lists, strings, numbers, booleans, null.

    No tag builds an object (``!!python/...`` is refused), a mapping may not repeat a key and
    nesting stops at :data:`MAX_DEPTH`; a problem raises :class:`InputError` naming
    ``source`` and the line, in one line.
    """
    try:
        return yaml.load(text, Loader=_BoundedLoader)  # noqa: S506 - a SafeLoader subclass
    except yaml.MarkedYAMLError as error:
        mark = error.problem_mark or error.context_mark
        where = f"line {mark.line + 1}, column {mark.column + 1}: " if mark else ""
        problem = " ".join(str(error.problem or error.context or "").split())
        raise InputError(source, f"not valid YAML: {where}{problem}") from None
    except yaml.YAMLError as error:
        raise InputError(source, f"not valid YAML: {' '.join(str(error).split())}") from None


class _BoundedLoader(getattr(yaml, "CSafeLoader", yaml.SafeLoader)):  # libyaml where built
    """PyYAML's safe loader (its libyaml parser, 10x faster than the Python one, where PyYAML
    was built with it) with a nesting limit and no repeated keys."""

    def construct_document(self, node: yaml.Node) -> Any:
        deepest: dict[int, int] = {}
        stack = [(node, 1)]
        while stack:  # iterative, and each node once per depth: aliases may share nodes
            current, depth = stack.pop()
            if depth > MAX_DEPTH:
                raise yaml.constructor.ConstructorError(
                    None, None, f"nested more than {MAX_DEPTH} levels deep", current.start_mark
                )
            if deepest.get(id(current), 0) >= depth:
                continue
            deepest[id(current)] = depth
            if isinstance(current, yaml.SequenceNode):
                stack.extend((child, depth + 1) for child in current.value)
            elif isinstance(current, yaml.MappingNode):
                stack.extend((child, depth + 1) for pair in current.value for child in pair)
        if (values := _expanded_size(node, {})) > MAX_YAML_VALUES:
            raise yaml.constructor.ConstructorError(
                None, None, f"its aliases expand to {values:.3g} values (at most "
                f"{MAX_YAML_VALUES:,}): a billion-laughs document", node.start_mark,
            )  # fmt: skip
        return super().construct_document(node)

    def construct_mapping(self, node: yaml.MappingNode, deep: bool = False) -> dict[Any, Any]:
        seen: set[Any] = set()
        for key_node, _ in node.value:
            key = self.construct_object(key_node, deep=deep)
            if isinstance(key, (str, int, float, bool)) and key in seen:
                raise yaml.constructor.ConstructorError(
                    None, None, f"the key {key!r} appears twice in one mapping", key_node.start_mark
                )
            seen.add(key)
        return super().construct_mapping(node, deep=deep)


def _expanded_size(node: yaml.Node, sizes: dict[int, int]) -> int:
    """The number of values in ``node`` with every alias expanded (a shared node counts each
    time it is used), each shared node computed once; the depth is already bounded."""
    if id(node) not in sizes:
        if isinstance(node, yaml.SequenceNode):
            children = node.value
        elif isinstance(node, yaml.MappingNode):
            children = [child for pair in node.value for child in pair]
        else:
            children = []
        sizes[id(node)] = 1 + sum(_expanded_size(child, sizes) for child in children)
    return sizes[id(node)]


@contextlib.contextmanager
def _no_garbage_collection() -> Iterator[None]:
    """Pause the cyclic garbage collector: parsing a challenge-size file creates millions of
    lists, and the collections those allocations trigger (each walking the whole growing
    heap) took about two thirds of the parse time. JSON cannot hold reference cycles, so
    nothing is lost; the previous state is restored."""
    was_enabled = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if was_enabled:
            gc.enable()


def write_json(path: str | os.PathLike[str], obj: Any, pretty: bool = False) -> None:
    """Write ``obj`` (numpy arrays and scalars allowed) as JSON to ``path`` atomically, after
    :func:`check_finite` (a NaN or an infinity is refused, naming the value: where a value is
    not defined, ``obj`` holds ``None``).

    ``pretty``, for files people read (metrics, settings, manifests): Python's :mod:`json`,
    indented by two spaces, with a final newline. Otherwise compact :func:`json_bytes`, for data
    (fast on large arrays).
    """
    check_finite(obj, path)
    if pretty:
        with atomic_open(path, "w") as handle:
            json.dump(obj, handle, indent=2, default=_builtin, allow_nan=False)
            handle.write("\n")
    else:
        with atomic_open(path, "wb") as handle:
            handle.write(json_bytes(obj))


def write_npz(path: str | os.PathLike[str], arrays: Mapping[str, Any]) -> None:
    """Write ``arrays`` as an uncompressed ``.npz`` atomically, after :func:`check_finite`
    (each array by its name)."""
    check_finite(dict(arrays), path)
    with atomic_open(path, "wb") as handle:
        np.savez(handle, **arrays)


def check_finite(obj: Any, path: str | os.PathLike[str], name: str = "") -> None:
    """Raise :class:`InputError` naming ``path`` and the value (``hands.0.joints_m``) when
    ``obj`` holds a NaN or an infinity: in a float, a numpy array or scalar, or nested in
    mappings, lists and tuples."""
    stack: list[tuple[str, Any]] = [(name, obj)]
    while stack:
        where, value = stack.pop()
        if isinstance(value, Mapping):
            stack.extend((_join(where, key), item) for key, item in value.items())
        elif isinstance(value, (list, tuple)):
            if value and all(type(item) is float for item in value):
                value = np.asarray(value)  # a long list of floats at numpy's speed
            else:
                stack.extend((_join(where, i), item) for i, item in enumerate(value))
                continue
        if isinstance(value, (np.ndarray, np.generic)) and np.issubdtype(value.dtype, np.inexact):
            bad = int(np.size(value) - np.count_nonzero(np.isfinite(value)))
            if bad:
                raise InputError(
                    path, f"{where or 'the value'}: {bad} NaN or infinite values; nothing written"
                )
        elif isinstance(value, float) and not math.isfinite(value):
            raise InputError(path, f"{where or 'the value'}: {value}; nothing written")


def _join(where: str, key: Any) -> str:
    return f"{where}.{key}" if where else str(key)


def json_bytes(obj: Any) -> bytes:
    """``obj`` as compact UTF-8 JSON by orjson: numpy arrays are serialised without Python
    lists; a NaN or an infinity becomes ``null``."""
    return orjson.dumps(obj, option=orjson.OPT_SERIALIZE_NUMPY)


def _builtin(obj: Any) -> Any:
    """A numpy array or scalar as Python lists and numbers, for :mod:`json`."""
    if isinstance(obj, (np.ndarray, np.generic)):
        return obj.tolist()
    raise TypeError(f"Object of type {type(obj).__name__} is not JSON serializable")


def check_output_path(path: str | os.PathLike[str]) -> None:
    """The one output-path policy: a file handuq writes replaces a regular file or nothing.

    Refused, with :class:`InputError` naming ``path``: a target that exists and is not a
    regular file (a device, a pipe, a socket, a folder) or is a symbolic link (renaming over
    it would replace the link, not the file), and any target in ``/dev`` (but ``/dev/shm``),
    ``/proc`` or ``/sys``, wherever the path's links lead.
    """
    target = Path(path)
    _check_place(target)
    try:
        mode = target.lstat().st_mode
    except (FileNotFoundError, NotADirectoryError):  # nothing there; the folder is checked apart
        return
    except OSError as error:
        raise InputError(target, f"cannot write: {error.strerror}") from None
    if stat.S_ISLNK(mode):
        raise InputError(target, "is a symbolic link; give the path of the file itself")
    if stat.S_ISDIR(mode):
        raise InputError(target, "is a folder; give the path of the file to write")
    if not stat.S_ISREG(mode):
        raise InputError(
            target,
            "is not a regular file (a device, a pipe or a socket); "
            "handuq writes only regular files",
        )


def _check_place(target: Path) -> None:
    """Refuse a path that lies in a system folder once its links are followed."""
    resolved = Path(os.path.realpath(target))
    for folder in _SYSTEM_FOLDERS:
        if resolved.is_relative_to(folder) and not any(
            resolved.is_relative_to(scratch) for scratch in _SCRATCH_FOLDERS
        ):
            raise InputError(target, f"cannot write in {folder}: a system folder, not storage")


def check_writable_folder(path: str | os.PathLike[str]) -> None:
    """Refuse an output folder that cannot be created or written, without creating it.

    ``path``, if it exists, must be a folder outside the system folders
    (:func:`check_output_path`); the nearest existing folder at or above it must be one in
    which a file can be created (probed with an anonymous temporary file, so it holds for root
    too: a read-only mount). Raises :class:`InputError` naming ``path``.
    """
    target = Path(path)
    _check_place(target)
    if target.exists() and not target.is_dir():
        raise InputError(target, "exists and is a file, not a folder; give a folder")
    _check_folder(target, target)


def check_writable_file(path: str | os.PathLike[str]) -> None:
    """Refuse an output file path that :func:`check_output_path` refuses or whose folder
    cannot be written."""
    target = Path(path)
    check_output_path(target)
    _check_folder(target.parent, target)


def _check_folder(folder: Path, named: Path) -> None:
    """:func:`check_writable_folder` of ``folder``, the error naming ``named``."""
    try:
        existing = folder
        while not existing.exists():
            existing = existing.parent
        if not existing.is_dir():
            raise InputError(named, f"cannot write: {existing} is a file, not a folder")
        with tempfile.TemporaryFile(dir=existing):
            pass
    except OSError as error:
        problem = error.strerror or str(error)
        raise InputError(named, f"cannot write in {existing} ({problem})") from None


def lock_file(folder: str | os.PathLike[str]) -> Path:
    """The lock file of the output folder ``folder``: ``.NAME.lock`` beside it (in the folder
    its links lead to), never inside it, so that a lock makes no folder look non-empty or like
    a run, and a folder that does not exist yet has one too."""
    real = Path(os.path.realpath(folder))
    return real.parent / f".{real.name}.lock"


@contextlib.contextmanager
def hold_folder(folder: str | os.PathLike[str]) -> Iterator[None]:
    """Hold the one writer's lock of the output folder ``folder`` while the block runs.

    The lock is an exclusive ``fcntl.flock`` on :func:`lock_file`; a second writer, in this
    process or another, is refused at once with :class:`InputError` naming ``folder``. The
    kernel drops the lock with the process (a signal, a kill), so a lock file left behind
    holds nothing; the block's end removes it, and the parent folders made for it if they are
    still empty. A folder whose parent cannot be made or written is not locked: the command's
    own check refuses it, as no writer can write there.
    """
    _check_place(Path(folder))  # no lock file in /dev, /proc or /sys
    path = lock_file(folder)
    made = _make_parents(path.parent)
    try:
        handle = _locked(path, folder) if path.parent.is_dir() else None
        try:
            yield
        finally:
            if handle is not None:
                path.unlink(missing_ok=True)  # still held: no one else has it meanwhile
                handle.close()
    finally:
        for parent in made:
            with contextlib.suppress(OSError):
                parent.rmdir()


def _locked(path: Path, folder: str | os.PathLike[str]) -> IO[bytes] | None:
    """``path`` opened and locked (``None`` where it cannot be created); the lock is taken
    again when the file was replaced meanwhile (a writer ending removes it)."""
    while True:
        try:
            handle = open(path, "ab")  # noqa: SIM115 - held until the block of hold_folder ends
        except OSError:
            return None
        try:
            fcntl.flock(handle.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            handle.close()
            raise InputError(
                folder, f"another handuq command is writing this folder (it holds {path})"
            ) from None
        try:
            same = os.path.samestat(os.stat(path), os.fstat(handle.fileno()))
        except FileNotFoundError:
            same = False
        if same:
            return handle
        handle.close()


def _make_parents(folder: Path) -> list[Path]:
    """Make ``folder`` and its missing parents; returns those made, innermost first."""
    missing = []
    while not folder.exists() and folder != folder.parent:
        missing.append(folder)
        folder = folder.parent
    made = []
    for parent in reversed(missing):
        try:
            parent.mkdir()
        except FileExistsError:
            continue
        except OSError:
            break
        made.insert(0, parent)
    return made

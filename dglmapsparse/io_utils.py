"""Small I/O helpers shared by every stage: the input-error type and atomic outputs.

May import: nothing of the package.
"""

import contextlib
import os
import shutil
import tempfile
from pathlib import Path


class InputError(Exception):
    """Bad user input. The CLI prints it as one line, ``PATH: problem``, and exits non-zero."""

    def __init__(self, path, problem):
        self.path = str(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}")


MARKER = ".dglmapsparse-output"


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised like SIGINT's KeyboardInterrupt so that every ``atomic_dir`` / ``atomic_file``
    on the stack removes its temporary output (Python's default SIGTERM exits without unwinding)."""


def _raise_terminated(signum, frame):
    raise Terminated()


@contextlib.contextmanager
def sigterm_as_interrupt():
    """For the block, SIGTERM raises ``Terminated`` (a KeyboardInterrupt) in the main thread."""
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread():
        yield
        return
    # pycolmap's import installs glog's failure handler for SIGTERM (a stack dump, then death):
    # import it first, so that ours is the one installed
    import pycolmap  # noqa: F401

    previous = signal.signal(signal.SIGTERM, _raise_terminated)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, signal.SIG_DFL if previous is None else previous)


@contextlib.contextmanager
def atomic_dir(out):
    """Yield a temporary folder beside ``out``; move it into place only if the block succeeds.

    The temporary folder lives in the same parent so the final rename is atomic, and an
    interrupted or failed write leaves neither a half-written ``out`` nor the temporary folder.
    An existing ``out`` is replaced only if it is empty or one of our outputs (it holds MARKER):
    a mistyped --out must never delete someone's data.
    """
    out = Path(out).absolute()
    if out.exists() and (not out.is_dir() or (any(out.iterdir()) and not (out / MARKER).exists())):
        raise InputError(out, "exists and was not written by dglmapsparse: remove it or choose another output")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.tmp-", dir=out.parent))
    tmp.chmod(0o777 & ~_umask())  # mkdtemp's 0700 would make our outputs private
    try:
        yield tmp
        (tmp / MARKER).write_text("written by dglmapsparse; safe to replace\n")
        if out.exists():
            trash = Path(tempfile.mkdtemp(prefix=f".{out.name}.old-", dir=out.parent))
            os.replace(out, trash / out.name)
            os.replace(tmp, out)
            shutil.rmtree(trash, ignore_errors=True)
        else:
            os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def _umask():
    mask = os.umask(0)
    os.umask(mask)
    return mask


@contextlib.contextmanager
def atomic_file(path):
    """Yield a temporary path beside ``path``; rename it to ``path`` only if the block succeeds."""
    path = Path(path).absolute()
    if path.is_dir():
        raise InputError(path, "is a folder, expected a file name")
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.tmp-", dir=path.parent)
    os.fchmod(fd, 0o666 & ~_umask())  # mkstemp's 0600 would make our outputs private
    os.close(fd)
    try:
        yield Path(tmp)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def finite_or_none(value):
    """``value`` with every NaN or infinite float (a solver's -inf bound, an infinite gap) made
    None, and numpy scalars made Python ones: JSON has no NaN or Infinity, and Python's json
    writes them anyway, as tokens other readers refuse."""
    import math

    import numpy as np

    if isinstance(value, dict):
        return {k: finite_or_none(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [finite_or_none(v) for v in value]
    if isinstance(value, np.ndarray):
        return finite_or_none(value.tolist())
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return float(value) if math.isfinite(value) else None
    return value


def to_json(doc, **kwargs):
    """Strict JSON text of ``doc``: non-finite floats become null (see finite_or_none)."""
    import json

    return json.dumps(finite_or_none(doc), allow_nan=False, **kwargs)


def map_fingerprint(points_xyz):
    """A short hash of a map's point positions, in id order: what selections, labels and scores
    record so that one made for another map (even of the same size) is refused."""
    import hashlib

    import numpy as np

    xyz = np.ascontiguousarray(np.asarray(points_xyz, dtype=np.float64)[:, :3])
    return hashlib.sha256(xyz.tobytes()).hexdigest()[:16]


@contextlib.contextmanager
def run_lock(folder, what="run folder"):
    """Hold an exclusive lock on ``folder`` (created if needed) for the block: a second run on the
    same folder is refused at once instead of interleaving its writes with the first's. The
    lock is the kernel's (flock), so a killed run never leaves a stale one."""
    import fcntl

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    fd = os.open(folder / ".lock", os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 64, 0).decode(errors="replace").strip()
            by = f" (pid {holder})" if holder else ""
            raise InputError(folder, f"another run is using this {what}{by}: wait for it to end or choose another")
        os.ftruncate(fd, 0)
        os.pwrite(fd, str(os.getpid()).encode(), 0)
        yield folder
    finally:
        os.close(fd)  # releases the lock


def script_path(name):
    """Full path of a console script installed beside this interpreter (kapture's, COLMAP's)."""
    import sys

    local = Path(sys.executable).parent / name
    found = local if local.exists() else shutil.which(name)
    if not found:
        raise RuntimeError(f"{name} not found: install the pinned stack (see docs/stack.md)")
    return str(found)


def run_tool(cmd, log_path, cwd=None):
    """Run an external pipeline step, logging its output; raise with the log's tail on failure."""
    import subprocess
    import sys

    env = dict(os.environ)
    # kapture-localization's pipelines call kapture's scripts by name: put ours first.
    env["PATH"] = str(Path(sys.executable).parent) + os.pathsep + env.get("PATH", "")
    with open(log_path, "a") as log:
        log.write("$ " + " ".join(map(str, cmd)) + "\n")
        log.flush()
        rc = subprocess.call([str(c) for c in cmd], stdout=log, stderr=subprocess.STDOUT, cwd=cwd, env=env)
    if rc != 0:
        tail = Path(log_path).read_text().splitlines()[-15:]
        raise RuntimeError(
            f"{Path(str(cmd[1] if cmd[0] == sys.executable else cmd[0])).name} failed (exit {rc}); "
            f"log {log_path}:\n" + "\n".join(tail)
        )


# A single write() of a large buffer ran at ~300 MB/s here, 4 MB pieces at ~4 GB/s (np.save of the
# paper slice's 720 MB of descriptors: 2.4 s against 0.2 s); np.load reads quickly as it is.
IO_CHUNK = 1 << 22


def save_npy(path, array):
    """np.save, written in IO_CHUNK pieces; np.load reads the file."""
    import numpy as np

    array = np.ascontiguousarray(array)
    with open(path, "wb") as f:
        np.lib.format.write_array_header_1_0(f, np.lib.format.header_data_from_array_1_0(array))
        data = memoryview(array.reshape(-1)).cast("B") if array.size else memoryview(b"")
        for lo in range(0, len(data), IO_CHUNK):
            f.write(data[lo : lo + IO_CHUNK])

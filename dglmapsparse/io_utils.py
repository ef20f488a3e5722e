"""Small I/O helpers shared by every stage: the input-error type and atomic outputs."""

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


@contextlib.contextmanager
def atomic_file(path):
    """Yield a temporary path beside ``path``; rename it to ``path`` only if the block succeeds."""
    path = Path(path).absolute()
    if path.is_dir():
        raise InputError(path, "is a folder, expected a file name")
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.tmp-", dir=path.parent)
    os.close(fd)
    try:
        yield Path(tmp)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def script_path(name):
    """Full path of a console script installed beside this interpreter (kapture's, COLMAP's)."""
    import sys

    local = Path(sys.executable).parent / name
    found = local if local.exists() else shutil.which(name)
    if not found:
        raise RuntimeError(f"{name} not found: install the pinned stack (see README)")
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

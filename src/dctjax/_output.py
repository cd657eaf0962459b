"""Output folders of every job: the marker, atomic folders, work folders, the writers, provenance.

Every job of the package (simulate, reproduce, montecarlo, calibrate, compare-friction,
optimise) writes its output through this module, so that one rule holds for all of them:

- **A folder is an earlier dctjax output only when it says so.** Every folder the package
  writes holds `MARKER` (`.dctjax-output.json`: the package name, its version, the job, the
  command line and the UTC time; `marker_record`). A job replaces an existing `--out` only if
  it is empty or holds a valid marker (`read_marker`); any other folder, even one holding a
  file named `metrics.json`, is the user's, and is refused with an `OutputError` naming it,
  before any solve, and never touched.
- **Nothing is lost.** `OutputFolder` writes into a temporary hidden sibling and renames it
  into place only when the job succeeds; an exception or a Ctrl-C removes the temporary
  folder and leaves an earlier output byte-identical.
- **Resumable jobs keep their pieces beside the output, not in it.** `WorkFolder` is a
  hidden sibling that survives an interrupted run, with a manifest of everything that sets
  the result; a rerun with the same manifest picks the pieces up, a rerun with another
  manifest is refused (naming the differing keys). The output is assembled from the pieces
  only when every piece is present, through an `OutputFolder`, and the work folder is
  removed after.

Which folder holds what, for an output `--out PARENT/NAME`:

=========================  ==================================================================
`PARENT/NAME/`             the last complete output: `MARKER` and the job's files; untouched
                           until a new run of the job has finished writing its replacement
`PARENT/.NAME.partial-*/`  the replacement while it is written; renamed to `NAME` on success,
                           removed on failure (a process killed outright, SIGKILL, can leave
                           one behind; it is never read)
`PARENT/.NAME.previous-*`  the old output for the instant of the swap, then deleted
`PARENT/.NAME.work/`       resumable jobs only: `MARKER` (state "work"), `manifest.json` and
                           the pieces (Monte-Carlo `chunks/`, the optimiser's checkpoint);
                           kept while the run is unfinished, removed once its output is in place
=========================  ==================================================================

A resumable job uses it so: `work = WorkFolder(out, job, manifest, option)` before any solve
(the option it names in errors: `--out`, or `--resume` for a job continued by that option);
each finished piece written into `work.piece(...)` (`save_npz`, `write_json`); on a rerun the
pieces read back with `load_npz` / `read_json`, a `DamagedFileError` meaning "compute this
piece again" (or, for a piece that cannot be recomputed, refuse with that message); and
`work.finish(write)` once every piece is present.

The readers here (`read_json`, `load_npz`) run no code from data: JSON is parsed strictly and
`.npz` files are read with `allow_pickle=False`. A file that cannot be read raises
`DamagedFileError` naming it, for the job to recompute the piece or refuse the run.

Also here, shared by every job: the strict JSON writer (non-finite numbers become null and
are listed, `strict_json`, `write_json`), the CSV and Parquet writers of columns
(`write_csv`, `write_parquet`), `replace_file` (one file atomically) and `provenance` (the
package version, the XLA flags and the inputs of a run).
"""

from __future__ import annotations

import abc
import contextlib
import contextvars
import csv
import dataclasses
import datetime
import importlib.metadata
import json
import math
import os
import shutil
import sys
import tempfile
import zipfile
from collections.abc import Callable, Iterator, Mapping, Sequence
from typing import Any

import numpy as np

from ._parameter import as_dict

PACKAGE = "dctjax"
MARKER = ".dctjax-output.json"
"""The file that makes a folder a dctjax output (`marker_record`), which a new run of the
package may replace."""

MANIFEST = "manifest.json"
"""The file of a work folder that says which run its pieces belong to."""

MARKER_STATES = ("complete", "work")
"""`"complete"`: an output folder; `"work"`: the work folder of an unfinished run."""

_COMMAND: contextvars.ContextVar[list[str] | None] = contextvars.ContextVar(
    "dctjax_command", default=None
)


class OutputError(ValueError):
    """An output location that cannot be written or may not be replaced (raised before any
    solve)."""


class DamagedFileError(ValueError):
    """A file the package wrote (a chunk, a manifest, a checkpoint) that cannot be read: the
    message names it."""


# --- the marker ----------------------------------------------------------------------------


@contextlib.contextmanager
def recorded_command(argv: Sequence[str]) -> Iterator[None]:
    """Within the block, markers record `argv` as the command line (the CLI sets it to
    `["dctjax", *arguments]`; elsewhere `sys.argv` is recorded)."""
    token = _COMMAND.set(list(argv))
    try:
        yield
    finally:
        _COMMAND.reset(token)


def package_version() -> str:
    """The installed dctjax version, or the source tree's `__version__` if not installed."""
    try:
        return importlib.metadata.version(PACKAGE)
    except importlib.metadata.PackageNotFoundError:
        return str(getattr(sys.modules.get(PACKAGE), "__version__", "unknown"))


def marker_record(job: str, state: str = "complete") -> dict[str, Any]:
    """The content of `MARKER`: package, version, job, state, command line and UTC time."""
    if state not in MARKER_STATES:
        raise ValueError(f"marker state: allowed {MARKER_STATES}, got {state!r}")
    command = _COMMAND.get()
    return {
        "package": PACKAGE,
        "version": package_version(),
        "job": job,
        "state": state,
        "command": list(sys.argv) if command is None else command,
        "utc": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
    }


def write_marker(folder: str, job: str, state: str = "complete") -> None:
    """Write `MARKER` into `folder` (atomically)."""
    write_json(os.path.join(folder, MARKER), marker_record(job, state))


def read_marker(folder: str) -> dict[str, Any] | None:
    """The marker of `folder` if it holds a valid one (a JSON object with `"package":
    "dctjax"`, a job and a known state), else None. Never raises on a bad file: a folder
    whose marker cannot be read is simply not a dctjax output."""
    path = os.path.join(folder, MARKER)
    if not os.path.isfile(path) or os.path.islink(path):
        return None
    try:
        with open(path, encoding="utf-8") as f:
            record = json.loads(f.read(1 << 16), parse_constant=_refuse_constant)
    except (OSError, ValueError, UnicodeDecodeError):
        return None
    if (
        isinstance(record, dict)
        and record.get("package") == PACKAGE
        and isinstance(record.get("job"), str)
        and record.get("state") in MARKER_STATES
    ):
        return record
    return None


def _refuse_constant(name: str):
    raise ValueError(f"non-standard JSON constant {name}")


def _describe(folder: str) -> str:
    """What a refused folder holds, for the message (a few names)."""
    try:
        names = sorted(os.listdir(folder))
    except OSError:
        return "cannot be listed"
    shown = ", ".join(names[:4]) + (", ..." if len(names) > 4 else "")
    return f"holds {shown}"


# --- output folders ------------------------------------------------------------------------


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def check_output(out: str, job: str, option: str = "--out") -> tuple[str, str, str]:
    """Check that `out` may become `job`'s output (`OutputError` naming `option` otherwise):
    it does not exist, or is an empty folder, or a folder holding a valid `MARKER` of `job`;
    it is not the current folder or above it; its parent can be created. Returns (the real
    path, its parent, its base name). Writes nothing but the missing parents."""
    target = os.path.realpath(out)
    parent, base = os.path.split(target)
    if not base:
        raise OutputError(f"{option} {out}: cannot replace the root folder")
    cwd = os.path.realpath(os.getcwd())
    if cwd == target or cwd.startswith(target + os.sep):
        raise OutputError(
            f"{option} {out}: is the current folder or holds it; a run replaces "
            "its output folder, so choose a folder below it"
        )
    if os.path.lexists(target) and not os.path.isdir(target):
        raise OutputError(f"{option} {out}: exists and is not a folder")
    if os.path.isdir(target) and os.listdir(target):
        marker = read_marker(target)
        if marker is None:
            raise OutputError(
                f"{option} {out}: exists and is not a dctjax output (no valid {MARKER}; it "
                f"{_describe(target)}); a run replaces its output folder, so choose a new "
                "or empty folder"
            )
        if marker["job"] != job or marker["state"] != "complete":
            raise OutputError(
                f"{option} {out}: holds the output of dctjax {marker['job']}"
                f"{'' if marker['state'] == 'complete' else ' (unfinished)'}, not of {job}; "
                "choose another folder"
            )
    ancestor = parent
    while not os.path.lexists(ancestor):
        ancestor = os.path.dirname(ancestor)
    if not os.path.isdir(ancestor):
        raise OutputError(f"{option} {out}: {ancestor} is a file, not a folder")
    try:
        os.makedirs(parent, exist_ok=True)
    except OSError as e:
        raise OutputError(
            f"{option} {out}: cannot create the folder {parent}: {e.strerror or e}"
        ) from None
    if not os.access(parent, os.W_OK | os.X_OK):
        raise OutputError(f"{option} {out}: cannot write in {parent}")
    return target, parent, base


class _Staged(abc.ABC):
    """A folder staged at `.path` that `commit` puts into place: as a context manager it
    commits on a normal exit and discards on an exception (the earlier output stays)."""

    path: str

    @abc.abstractmethod
    def commit(self) -> None:
        """Put the staged folder into place."""

    def discard(self) -> None:
        """Remove the temporary folder (the previous output stays)."""
        shutil.rmtree(self.path, ignore_errors=True)

    def __enter__(self):
        return self

    def __exit__(self, kind, value, traceback) -> None:
        if kind is None:
            try:
                self.commit()
            except BaseException:
                self.discard()
                raise
        else:
            self.discard()


class OutputFolder(_Staged):
    """A temporary folder beside `out` that becomes `out`, with `MARKER` of `job`, only when
    the run succeeds.

    Built before the solve, so an output that cannot be written is found at once
    (`check_output`: an existing `out` is replaced only if it is empty or `job`'s earlier
    output). Use as a context manager: the body writes into `.path`; on a normal exit the
    marker is written and the folder renamed to `out` (a previous `out` is moved aside first
    and removed after), on an exception (KeyboardInterrupt included) it is removed and a
    previous `out` is left as it was. `option` is the command-line option named in errors.
    """

    def __init__(self, out: str, job: str, option: str = "--out"):
        self.out = out
        self.job = job
        self.option = option
        self.target, parent, base = check_output(out, job, option)
        try:
            self.path = tempfile.mkdtemp(prefix=f".{base}.partial-", dir=parent)
        except OSError as e:
            raise OutputError(
                f"{option} {out}: cannot write in {parent}: {e.strerror or e}"
            ) from None
        os.chmod(self.path, 0o777 & ~_umask())  # mkdtemp's 0700 would outlive the rename

    def commit(self) -> None:
        """Write the marker and rename the temporary folder to `out`, replacing a previous
        output of the job (checked again: a folder that appeared meanwhile is not replaced)."""
        write_marker(self.path, self.job)
        previous = None
        if os.path.isdir(self.target) and os.listdir(self.target):
            check_output(self.out, self.job, self.option)
        if os.path.isdir(self.target):
            previous = tempfile.mkdtemp(
                prefix=f".{os.path.basename(self.target)}.previous-",
                dir=os.path.dirname(self.target),
            )
            os.rmdir(previous)
            os.rename(self.target, previous)
        try:
            os.rename(self.path, self.target)
        except BaseException:
            if previous is not None:
                os.rename(previous, self.target)
            raise
        if previous is not None:
            shutil.rmtree(previous, ignore_errors=True)


def work_path(out: str) -> str:
    """The work folder of the output `out`: `PARENT/.NAME.work`."""
    parent, base = os.path.split(os.path.realpath(out))
    return os.path.join(parent, f".{base}.work")


class WorkFolder:
    """The work folder of a resumable job (`work_path(out)`), holding `MANIFEST` and the pieces.

    On construction: `out` is checked as `OutputFolder` would (`check_output`); an existing
    work folder is taken up if its marker is `job`'s and its manifest equals `manifest`,
    refused otherwise (`OutputError` naming the differing keys, or `DamagedFileError` naming
    an unreadable manifest); a missing one is created with the marker (state "work") and the
    manifest. `manifest` must be a JSON-able dict (`strict_json` is applied). `resumed` says
    whether pieces of an earlier run may be present. `finish(write)` assembles the output;
    `remove()` deletes the work folder.
    """

    def __init__(self, out: str, job: str, manifest: Mapping[str, Any], option: str = "--out"):
        self.out = out
        self.job = job
        self.option = option
        self.manifest = strict_json(dict(manifest))[0]
        check_output(out, job, option)
        self.path = work_path(out)
        self.resumed = os.path.lexists(self.path)
        if self.resumed:
            self._take_up()
        else:
            self._create()

    def _take_up(self) -> None:
        label = f"{self.option} {self.out}"
        if not os.path.isdir(self.path) or os.path.islink(self.path):
            raise OutputError(f"{label}: its work folder {self.path} is not a folder")
        marker = read_marker(self.path)
        if marker is None:
            raise OutputError(
                f"{label}: {self.path} exists and is not a dctjax work folder (no valid "
                f"{MARKER}); remove or rename it"
            )
        if marker["job"] != self.job or marker["state"] != "work":
            raise OutputError(
                f"{label}: {self.path} is the work folder of dctjax {marker['job']}, "
                f"not of {self.job}; remove or rename it"
            )
        path = os.path.join(self.path, MANIFEST)
        if not os.path.isfile(path):
            raise DamagedFileError(
                f"{label}: the work folder's manifest {path} is missing; remove "
                f"{self.path} to start the run again"
            )
        old = read_json(path, f"{label}: the work folder's manifest")
        if old != self.manifest:
            diff = sorted(
                k
                for k in set(self.manifest) | set(old if isinstance(old, dict) else {})
                if not isinstance(old, dict) or old.get(k) != self.manifest.get(k)
            )
            raise OutputError(
                f"{label}: {self.path} holds an unfinished different {self.job} run "
                f"(differs in {', '.join(diff)}); resume that run with its own settings, or "
                "remove the work folder"
            )

    def _create(self) -> None:
        parent = os.path.dirname(self.path)
        tmp = None
        try:
            tmp = tempfile.mkdtemp(prefix=f"{os.path.basename(self.path)}.partial-", dir=parent)
            os.chmod(tmp, 0o777 & ~_umask())
            write_json(os.path.join(tmp, MANIFEST), self.manifest)
            write_marker(tmp, self.job, "work")
            try:
                os.rename(tmp, self.path)
            except OSError:
                # Another process of the same run created it first: take that one up.
                if not os.path.isdir(self.path):
                    raise
                shutil.rmtree(tmp, ignore_errors=True)
                self._take_up()
        except OSError as e:
            if tmp is not None:
                shutil.rmtree(tmp, ignore_errors=True)
            raise OutputError(
                f"{self.option} {self.out}: cannot write in {parent}: {e.strerror or e}"
            ) from None

    def piece(self, *parts: str) -> str:
        """The path of a piece inside the work folder (its parent folders created)."""
        path = os.path.join(self.path, *parts)
        os.makedirs(os.path.dirname(path), exist_ok=True)
        return path

    def earlier_output_matches(self) -> bool:
        """True when `out` is a complete output of `job` whose `MANIFEST` equals this run's
        (its pieces may then be read instead of computed again)."""
        target = os.path.realpath(self.out)
        marker = read_marker(target)
        if marker is None or marker["job"] != self.job or marker["state"] != "complete":
            return False
        try:
            return read_json(os.path.join(target, MANIFEST), "manifest") == self.manifest
        except (DamagedFileError, OSError):
            return False

    def finish(self, write: Callable[[str], Any], remove: bool = True) -> Any:
        """Write the output: `write(folder)` fills a new `OutputFolder` (which gets
        `MANIFEST` too); it replaces `out` on success, after which the work folder is removed
        (if `remove`). Returns what `write` returned."""
        with OutputFolder(self.out, self.job, self.option) as folder:
            result = write(folder.path)
            write_json(os.path.join(folder.path, MANIFEST), self.manifest)
        if remove:
            self.remove()
        return result

    def remove(self) -> None:
        shutil.rmtree(self.path, ignore_errors=True)


class OutputContainer(_Staged):
    """A folder that a job shares with others (`reproduce` writes its studies, figures and
    table into `out`, where `simulate`'s default outputs may live too): the job owns only the
    entries `names` in it.

    On construction: `out` is a folder or does not exist; if it exists, holds any of `names`
    and has no valid marker of `job`, it is refused (`OutputError` naming the entries: they
    are the user's). Everything is written into `.path`, a hidden staging folder inside
    `out`; on a normal exit of the context each entry of the staging folder replaces its
    namesake in `out` (folders swapped as `OutputFolder` does, files by `os.replace`), and
    `out` gets `job`'s marker; on an exception the staging folder is removed and `out` is as
    it was. Folders inside are staged with `job`'s marker too, so a later run may replace
    them.
    """

    def __init__(self, out: str, job: str, names: Sequence[str], option: str = "--out"):
        self.out = out
        self.job = job
        self.names = tuple(names)
        self.option = option
        self.target = os.path.realpath(out)
        if os.path.lexists(self.target) and not os.path.isdir(self.target):
            raise OutputError(f"{option} {out}: exists and is not a folder")
        marker = read_marker(self.target) if os.path.isdir(self.target) else None
        if marker is not None and (marker["job"] != job or marker["state"] != "complete"):
            raise OutputError(
                f"{option} {out}: holds the output of dctjax {marker['job']}, not of {job}; "
                "choose another folder"
            )
        if marker is None and os.path.isdir(self.target):
            clash = [n for n in self.names if os.path.lexists(os.path.join(self.target, n))]
            if clash:
                raise OutputError(
                    f"{option} {out}: holds {', '.join(clash)} but is not a dctjax {job} "
                    f"output (no valid {MARKER}); choose a new or empty folder"
                )
        for name in self.names:
            entry = os.path.join(self.target, name)
            if os.path.isdir(entry) and os.listdir(entry) and read_marker(entry) is None:
                raise OutputError(
                    f"{option} {out}: {entry} is not a dctjax output (no valid {MARKER}); "
                    "choose a new or empty folder"
                )
        check_writable_folder(out, option)
        try:
            self.path = tempfile.mkdtemp(prefix=f".{job}.partial-", dir=self.target)
        except OSError as e:
            raise OutputError(f"{option} {out}: cannot write in it: {e.strerror or e}") from None
        os.chmod(self.path, 0o777 & ~_umask())

    def folder(self, *parts: str) -> str:
        """A folder inside the staging folder (created, with `job`'s marker)."""
        path = os.path.join(self.path, *parts)
        os.makedirs(path, exist_ok=True)
        write_marker(path, self.job)
        return path

    def commit(self) -> None:
        staged = sorted(os.listdir(self.path))
        extra = [n for n in staged if n not in self.names]
        if extra:
            raise OutputError(f"{self.job}: staged {extra}, which it does not own")
        for name in staged:
            source = os.path.join(self.path, name)
            entry = os.path.join(self.target, name)
            if os.path.isdir(source) and not os.path.islink(source):
                previous = None
                if os.path.lexists(entry):
                    previous = os.path.join(self.path, f".{name}.previous")
                    os.rename(entry, previous)
                try:
                    os.rename(source, entry)
                except BaseException:
                    if previous is not None:
                        os.rename(previous, entry)
                    raise
                if previous is not None:
                    shutil.rmtree(previous, ignore_errors=True)
            else:
                os.replace(source, entry)
        write_marker(self.target, self.job)
        self.discard()


def check_writable_folder(out: str, option: str = "--out") -> None:
    """Create `out` if needed and check that files can be created in it (`OutputError`)."""
    if os.path.lexists(out) and not os.path.isdir(out):
        raise OutputError(f"{option} {out}: exists and is not a folder")
    try:
        os.makedirs(out, exist_ok=True)
        fd, probe = tempfile.mkstemp(prefix=".write-check-", dir=out)
        os.close(fd)
        os.remove(probe)
    except OSError as e:
        raise OutputError(f"{option} {out}: cannot write in it: {e.strerror or e}") from None


# --- files ---------------------------------------------------------------------------------


def replace_file(path: str, write: Callable[[str], Any]) -> None:
    """Write a file atomically: `write(tmp_path)` into a temporary file beside `path`, then
    `os.replace` it onto `path`; on failure `path` is untouched and the temporary removed."""
    folder, base = os.path.split(os.path.abspath(path))
    fd, tmp = tempfile.mkstemp(
        prefix=f".{base}.partial-", dir=folder, suffix=os.path.splitext(base)[1]
    )
    os.close(fd)
    try:
        write(tmp)
        os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise


def write_text(path: str, text: str) -> None:
    """Write `text` (UTF-8) to `path` atomically."""

    def write(tmp):
        with open(tmp, "w", encoding="utf-8") as f:
            f.write(text)

    replace_file(path, write)


def strict_json(data: Any) -> tuple[Any, list[str]]:
    """`data` with every non-finite float replaced by None, and the keys where that happened
    (`"speed_sync_s"`, `"events[3].t"`); NumPy and JAX values become Python ones."""
    bad: list[str] = []

    def walk(x, key):
        if isinstance(x, dict):
            return {str(k): walk(v, f"{key}.{k}" if key else str(k)) for k, v in x.items()}
        if isinstance(x, (list, tuple)):
            return [walk(v, f"{key}[{i}]") for i, v in enumerate(x)]
        if hasattr(x, "__array__") and not isinstance(x, (str, bytes)):
            x = np.asarray(x)
            return walk(x.tolist(), key) if x.ndim else walk(x.item(), key)
        if isinstance(x, bool) or x is None or isinstance(x, (int, str)):
            return x
        if isinstance(x, float):
            if math.isfinite(x):
                return x
            bad.append(key)
            return None
        return repr(x)

    return walk(data, ""), bad


def write_json(path: str, data: Any) -> list[str]:
    """Write `data` as strict JSON (non-finite floats as null, their keys listed under
    `"non_finite_keys"` of a dict), atomically; return those keys."""
    clean, bad = strict_json(data)
    if bad and isinstance(clean, dict):
        clean["non_finite_keys"] = bad
    write_text(path, json.dumps(clean, indent=2, allow_nan=False) + "\n")
    return bad


def read_json(path: str, what: str | None = None) -> Any:
    """The strict JSON of `path` (no NaN/Infinity); `DamagedFileError` naming `what` (or the
    path) and the path if it cannot be read or parsed."""
    label = what or path
    try:
        with open(path, encoding="utf-8") as f:
            return json.loads(f.read(), parse_constant=_refuse_constant)
    except (OSError, ValueError, UnicodeDecodeError) as e:
        reason = e.strerror if isinstance(e, OSError) and e.strerror else str(e)
        where = "" if label == path else f" {path}"
        raise DamagedFileError(f"{label}{where}: cannot be read as JSON ({reason})") from None


def _cell(v, digits: int) -> str:
    if isinstance(v, (bool, np.bool_, int, np.integer)):
        return str(int(v))
    if isinstance(v, (float, np.floating)):
        return f"{v:.{digits}g}"
    return str(v)


def write_csv(
    path: str,
    cols: Mapping[str, Sequence | np.ndarray],
    digits: int = 10,
    header: Sequence[str] | None = None,
) -> None:
    """Write equal-length columns as CSV atomically: a header row (`header`, default the
    keys), then one row per index; floats with `digits` significant digits, integers and
    booleans as integers, anything else as its text."""
    names = list(cols) if header is None else list(header)
    if len(names) != len(cols):
        raise ValueError(f"{path}: {len(names)} header names for {len(cols)} columns")

    def write(tmp):
        with open(tmp, "w", newline="", encoding="utf-8") as f:
            w = csv.writer(f)
            w.writerow(names)
            for row in zip(*cols.values(), strict=True):
                w.writerow([_cell(v, digits) for v in row])

    replace_file(path, write)


def write_parquet(path: str, cols: Mapping[str, Sequence | np.ndarray]) -> bool:
    """Write the columns as Parquet atomically if pyarrow is installed; False if it is not."""
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:
        return False
    table = pa.table({k: np.asarray(v) for k, v in cols.items()})
    replace_file(path, lambda tmp: pq.write_table(table, tmp))
    return True


def save_npz(path: str, data: Mapping[str, np.ndarray]) -> None:
    """Write numeric arrays as `.npz` atomically (object arrays are refused: they would need
    pickle to read)."""
    arrays = {k: np.asarray(v) for k, v in data.items()}
    for k, v in arrays.items():
        if v.dtype == object:
            raise ValueError(f"{path}: array {k!r} has dtype object; only numbers are stored")

    def write(tmp):
        with open(tmp, "wb") as f:
            np.savez(f, **arrays)

    replace_file(path, write)


def load_npz(path: str, what: str | None = None) -> dict[str, np.ndarray]:
    """Every array of the `.npz` file `path`, read without pickle; `DamagedFileError` naming
    `what` (or the path) if the file is truncated, not an `.npz`, or holds objects."""
    label = what or path
    try:
        with open(path, "rb") as f:
            z = np.load(f, allow_pickle=False)
            if not isinstance(z, np.lib.npyio.NpzFile):
                raise ValueError("not an .npz archive")
            with z:
                return {k: z[k] for k in z.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, KeyError) as e:
        reason = e.strerror if isinstance(e, OSError) and e.strerror else str(e) or type(e).__name__
        where = "" if label == path else f" {path}"
        raise DamagedFileError(f"{label}{where}: cannot be read ({reason})") from None


# --- provenance ----------------------------------------------------------------------------


def config_record(config) -> dict[str, Any]:
    """Every field of a dataclass (a `SolverConfig`) as plain values, for a run's record."""
    return {
        f.name: np.asarray(v).item() if isinstance(v, np.ndarray) else v
        for f in dataclasses.fields(config)
        for v in [getattr(config, f.name)]
    }


def provenance(
    scenario=None, params=None, config=None, overrides: Mapping | None = None, **inputs: Any
) -> dict[str, Any]:
    """What produced a run: the package version, the XLA flags of the process, every value of
    `params` and `scenario` (as overridden), the overrides given, the solver settings
    (`config`) and any other `inputs` of the job (by name). Absent arguments are left out."""
    record: dict[str, Any] = {
        "dctjax_version": package_version(),
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
    }
    if params is not None:
        record["parameters"] = as_dict(params)
    if scenario is not None:
        record["scenario"] = as_dict(scenario)
    if overrides is not None or scenario is not None:
        record["overrides"] = dict(overrides or {})
    if config is not None:
        record["solver_config"] = config_record(config)
    record.update(inputs)
    return record

"""A study's output folder: its marker (study.json, with the kind of study), the checks and the
preparation of --out, and atomic writes."""
from __future__ import annotations

import json
import os
import shutil
import sys
import tempfile
import time
from typing import Optional, Sequence

from experiments.study.cli import fail, os_error_text
from torch_rlmpc.learning.atomic import atomic_write


# the marker every study folder holds: what wrote it (so that --overwrite knows what it may delete)
MARKER = "study.json"


_KNOWN_NAMES = {"compare": {"summary.csv", "summary.md", "convergence.md", "claims.md", "history.npz", "figures",
                             "checkpoints", MARKER, "nominal", "poor"},
                "sensitivity": {"sensitivity.csv", "figures", MARKER}}
"""The names each kind of study writes at the top of its folder (for folders from before the marker)."""


def folder_kind(folder: str) -> Optional[str]:
    """The kind of study (``compare``, ``sensitivity``) that wrote ``folder``: its marker's ``kind``,
    or for a folder from before the marker the kind whose names it holds; None when something in it
    was not written by a study."""
    entries = os.listdir(folder)
    marker = os.path.join(folder, MARKER)
    if os.path.isfile(marker):
        try:
            with open(marker) as fh:
                info = json.load(fh)
        except (OSError, ValueError):
            info = None
        if isinstance(info, dict) and info.get("written_by") == "torch_rlmpc experiments":
            if isinstance(info.get("kind"), str):
                return info["kind"]
            return "sensitivity" if "sensitivity.csv" in entries else "compare"
    names = {e for e in entries if not e.startswith(".tmp-")}
    if "sensitivity.csv" in names and names <= _KNOWN_NAMES["sensitivity"]:
        return "sensitivity"
    if {"summary.csv", "history.npz", "checkpoints"} & names and names <= _KNOWN_NAMES["compare"]:
        return "compare"
    return None


def out_or_default(prog: str, out: Optional[str], kind: str) -> str:
    """--out as given (an empty or blank one is refused), or runs/<kind>-<timestamp>."""
    if out is None:
        return os.path.join("runs", f"{kind}-" + time.strftime("%Y%m%d-%H%M%S"))
    if not out.strip():
        fail(prog, f"--out {out!r} names no folder; give a folder (or leave --out out for runs/{kind}-<timestamp>)")
    return out


def check_out(prog: str, out: str, overwrite: bool, kind: str, keep: Sequence[str] = ()) -> None:
    """Every check of --out that :func:`prepare_out` makes, and none of its writes: a folder (or a
    path that can become one), empty, or with ``overwrite`` a folder of the same kind of study that
    holds none of ``keep``. A failure is one line (``fail``)."""
    check_out_path(prog, out)
    if not (os.path.isdir(out) and os.listdir(out)):
        return
    if not overwrite:
        fail(prog, f"--out {out!r} exists and is not empty; pass --overwrite (it deletes the old study's "
                   f"files) or choose another folder")
    real = os.path.realpath(out)
    for k in keep:
        rk = os.path.realpath(k)
        if rk == real or rk.startswith(real + os.sep):
            fail(prog, f"--overwrite would delete {k!r}, which this command reads; choose another --out")
    found = folder_kind(out)
    if found is None:
        fail(prog, f"--out {out!r} holds files that no study wrote (no {MARKER}); --overwrite deletes only "
                   f"a study's folder: choose another folder")
    if found != kind:
        fail(prog, f"--out {out!r} holds a {found} study ({MARKER}); --overwrite replaces only a {kind} "
                   f"study's folder: choose another folder")


def prepare_out(prog: str, out: str, overwrite: bool, kind: str, argv: Optional[Sequence[str]],
                keep: Sequence[str] = ()) -> None:
    """Make ``out`` ready for a new study, after every other check has passed.

    The checks are :func:`check_out`'s (an existing non-empty folder needs ``overwrite`` and must be a
    folder of the same ``kind`` of study, holding none of ``keep``); its entries are then removed (so a
    folder never mixes two studies). A probe file checks that the folder is writable. Any failure is
    one line (``fail``) naming the path and the cause. Writes the marker file.
    """
    check_out(prog, out, overwrite, kind, keep)
    if os.path.isdir(out):
        try:
            for e in os.listdir(out):
                p = os.path.join(out, e)
                if os.path.isdir(p) and not os.path.islink(p):
                    shutil.rmtree(p)
                else:
                    os.unlink(p)
        except OSError as exc:
            fail(prog, f"--overwrite could not delete the old study in {out!r}: " + os_error_text(exc))
    try:
        os.makedirs(out, exist_ok=True)
        probe_fd, probe = tempfile.mkstemp(prefix=".tmp-probe-", dir=out)
        os.close(probe_fd)
        os.unlink(probe)
        atomic_write_text(os.path.join(out, MARKER), json.dumps(
            {"written_by": "torch_rlmpc experiments", "kind": kind, "argv": list(argv or sys.argv[1:])}, indent=1) + "\n")
    except OSError as exc:
        fail(prog, os_error_text(exc, out))


def check_out_path(prog: str, out: str) -> None:
    """Checks of --out that need no file: not a file, and under a folder that can hold it."""
    if os.path.lexists(out) and not os.path.isdir(out):
        fail(prog, f"--out {out!r} exists and is not a folder")
    parent = os.path.dirname(os.path.abspath(out))
    while parent and not os.path.exists(parent):
        parent = os.path.dirname(parent)
    if parent and not os.path.isdir(parent):
        fail(prog, f"cannot write --out {out!r}: {parent!r} is a file, not a folder")


def atomic_write_text(path: str, text: str) -> None:
    """Write ``text`` to ``path`` atomically: a temporary file in the same folder, fsync, rename."""
    atomic_write(path, lambda fh: fh.write(text), binary=False)


def write_table(prog: str, out: str, text: str) -> int:
    """A rereading command's last step: ``text`` written to ``out`` atomically and printed; one line
    and exit 2 (``fail``) when it cannot be written. Returns 0."""
    try:
        atomic_write_text(out, text)
    except OSError as exc:
        fail(prog, f"cannot write {out!r}: {exc.strerror or exc}")
    sys.stdout.write(text)
    return 0


def remove_temp_files(folder: str) -> None:
    """Remove the ``.tmp-*`` files that a killed process left in ``folder`` and below."""
    for root, _, files in os.walk(folder):
        for f in files:
            if f.startswith(".tmp-"):
                try:
                    os.unlink(os.path.join(root, f))
                except OSError:
                    pass

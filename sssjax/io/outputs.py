"""Output folders that never lose a file sssjax did not write (docs/design.md, "Output folders").

Every verb that writes into a folder (``decode --out``, ``train --workdir``, ``evaluate --out``,
``adapt --out``) first *claims* the names it is about to write: each one that already exists must
be listed in the folder's manifest ``.sssjax-outputs.json`` by an earlier run of the same verb,
otherwise the verb stops with an error naming the file before anything is written. The claim is
recorded in the manifest before the first write, so a run interrupted half way still owns what it
left. ``relight`` keeps its own list in ``relight.json``; ``extract`` swaps whole dataset folders
(:func:`sssjax.io.dataset.write_dataset`).

A folder written by sssjax before manifests existed is recognised by its verb's signature file
(``legacy``: e.g. a ``decode.json`` that parses as a decode summary).
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Sequence
from pathlib import Path

MANIFEST = ".sssjax-outputs.json"


class OutputError(ValueError):
    """An output folder that holds files this verb did not write."""


def _manifest(out: Path) -> dict:
    path = out / MANIFEST
    if not path.is_file():
        return {}
    try:
        rec = json.loads(path.read_text())
    except ValueError as e:
        raise OutputError(f"{path}: unreadable ({e}); it records which files sssjax wrote here") from e
    if not isinstance(rec, dict) or not isinstance(rec.get("files", []), list):
        raise OutputError(f"{path}: expected an object with a 'files' list; it records which files sssjax wrote here")
    return rec


def claim_outputs(
    out: str | os.PathLike,
    names: Sequence[str],
    *,
    verb: str,
    flag: str = "--out",
    legacy: Callable[[Path], bool] | None = None,
    record: bool = True,
) -> Path:
    """Refuse, or record, that ``sssjax verb`` is about to write ``names`` (top-level entries) into
    ``out``. Raises :class:`OutputError` naming the first entry that exists but was not written by
    ``verb`` (or a folder another verb's manifest owns); otherwise creates ``out``, adds ``names``
    to its manifest and returns ``Path(out)``. Nothing is written before the check passes, and
    nothing at all with ``record=False`` (a check before a verb's heavy work)."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise OutputError(f"{flag} {out}: exists and is not a folder")
    rec = _manifest(out) if out.is_dir() else {}
    if rec and rec.get("verb") != verb:
        raise OutputError(
            f"{flag} {out}: written by `sssjax {rec.get('verb')}` (its {MANIFEST}); "
            f"choose another folder for `sssjax {verb}`"
        )
    own = {str(f) for f in rec.get("files", [])}
    if not rec and out.is_dir() and legacy is not None and legacy(out):
        own = set(names)  # written by an sssjax from before manifests
    for n in names:
        if (out / n).exists() and n not in own:
            raise OutputError(
                f"{flag} {out}: {out / n} exists and was not written by `sssjax {verb}`; choose an empty "
                f"folder (or one an earlier `sssjax {verb}` wrote): sssjax never overwrites a file it did not write"
            )
    if not record:
        return out
    out.mkdir(parents=True, exist_ok=True)
    files = sorted(own | set(names)) if rec or own else sorted(names)
    tmp = out / (MANIFEST + ".partial")
    tmp.write_text(json.dumps({"verb": verb, "files": files}, indent=1) + "\n")
    tmp.replace(out / MANIFEST)
    return out


def json_has(path: Path, *keys: str) -> bool:
    """Whether ``path`` is a JSON object holding ``keys`` (a verb's signature file, for ``legacy``)."""
    try:
        rec = json.loads(path.read_text())
    except (OSError, ValueError):
        return False
    return isinstance(rec, dict) and all(k in rec for k in keys)

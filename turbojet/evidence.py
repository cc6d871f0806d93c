"""A run's evidence, chained: a signed manifest of its outputs' hashes (issue 23 item 6).

``turbojet run`` ends by writing ``DIR/manifest.json``: the SHA-256 and size of every file of
the run folder (recursively; not the keys, not the manifest) and an HMAC-SHA256 over that list
with the run's *record key* (``DIR/record.key``, 0600, fresh per run like the SecOC keys).
``turbojet report --verify DIR`` recomputes both and names every file that changed, went
missing or is not covered (added later, e.g. a ``report/`` folder: listed, not a failure).

What it shows and what not (docs/threat-model.md): an edit by anyone without the record key
-- a copy of the folder passed on, an archive, a tool that rewrote ``metrics.json`` -- is
found. Whoever can write ``record.key``'s folder can also re-sign: keep the key elsewhere
(``--record-key-file`` at verification) when the folder itself is not trusted.
"""

from __future__ import annotations

import datetime
import hashlib
import hmac
import json
from dataclasses import dataclass, field
from pathlib import Path

from turbojet_shared.keys import KeyFileError, key_id, read_key_file

__all__ = ["MANIFEST", "RECORD_KEY", "UNSIGNED", "Verdict", "sign_run", "verify_run"]

MANIFEST = "manifest.json"
RECORD_KEY = "record.key"
#: never in the manifest: the keys (secrets, not evidence) and the manifest itself
UNSIGNED = frozenset({"secoc.key", "drill.key", RECORD_KEY, MANIFEST})
_CHUNK = 1 << 20


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as f:
        while chunk := f.read(_CHUNK):
            h.update(chunk)
    return h.hexdigest()


def _files(folder: Path) -> dict[str, Path]:
    """Every regular file under ``folder`` but the unsigned ones, by POSIX relative path."""
    return {p.relative_to(folder).as_posix(): p for p in sorted(folder.rglob("*"))
            if p.is_file() and not p.is_symlink() and p.relative_to(folder).as_posix()
            not in UNSIGNED}


def _canonical(body: dict) -> bytes:
    return json.dumps(body, sort_keys=True, separators=(",", ":")).encode()


def _mac(key: bytes, body: dict) -> str:
    return hmac.new(key, _canonical(body), hashlib.sha256).hexdigest()


def sign_run(folder: Path, key: bytes, since: float | None = None) -> Path:
    """Write ``folder/manifest.json`` over the folder's files as they are now; with ``since``
    (a ``time.time()``) only those written since then -- the run's own, not what an earlier
    run or report left in the folder (verification lists those as not covered)."""
    files = {name: {"sha256": _sha256(p), "bytes": p.stat().st_size}
             for name, p in _files(folder).items()
             if since is None or p.stat().st_mtime >= since}
    body = {"version": 1, "algorithm": "HMAC-SHA256 over the canonical JSON of this object "
            "without 'hmac' (sorted keys, no spaces)", "key_id": key_id(key),
            "signed_utc": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
            "files": files}
    out = folder / MANIFEST
    tmp = folder / f".{MANIFEST}.tmp"
    tmp.write_text(json.dumps({**body, "hmac": _mac(key, body)}, indent=1, sort_keys=True)
                   + "\n")
    tmp.replace(out)
    return out


@dataclass
class Verdict:
    """What :func:`verify_run` found."""

    signature_ok: bool
    changed: list[str] = field(default_factory=list)
    missing: list[str] = field(default_factory=list)
    not_covered: list[str] = field(default_factory=list)
    covered: int = 0

    @property
    def ok(self) -> bool:
        return self.signature_ok and not self.changed and not self.missing

    def lines(self, folder: Path) -> list[str]:
        out = []
        if not self.signature_ok:
            out.append(f"{folder / MANIFEST}: its signature does not hold (the manifest was "
                       "edited, or signed with another record key)")
        out += [f"{folder / n}: changed since the run signed it" for n in self.changed]
        out += [f"{folder / n}: missing (the run signed it)" for n in self.missing]
        out += [f"{folder / n}: not covered by the manifest (added after the run)"
                for n in self.not_covered]
        if self.ok:
            out.append(f"{folder}: {self.covered} file(s) as the run signed them")
        return out


def verify_run(folder: Path, key_file: Path | None = None) -> Verdict:
    """Check ``folder`` against its manifest with its record key (``key_file``, default
    ``folder/record.key``). Raises ValueError (one line) when there is nothing to check
    against: no manifest, an unreadable one, no usable key."""
    mpath = folder / MANIFEST
    if not mpath.is_file():
        raise ValueError(f"{folder} holds no {MANIFEST} (not a `turbojet run` folder, or one "
                         "from before manifests)")
    try:
        manifest = json.loads(mpath.read_text())
        claimed = manifest.pop("hmac")
        files = manifest["files"]
        if not isinstance(files, dict) or not isinstance(claimed, str):
            raise TypeError
    except (ValueError, KeyError, TypeError, AttributeError, UnicodeDecodeError):
        raise ValueError(f"{mpath} is not a manifest (unreadable JSON or no files/hmac)") from None
    kpath = key_file or folder / RECORD_KEY
    try:
        key = read_key_file(kpath, "record key file")
    except KeyFileError as exc:
        raise ValueError(str(exc)) from None
    verdict = Verdict(signature_ok=hmac.compare_digest(_mac(key, manifest), claimed))
    present = _files(folder)
    for name, entry in sorted(files.items()):
        p = present.get(name)
        if p is None:
            verdict.missing.append(name)
        elif not isinstance(entry, dict) or p.stat().st_size != entry.get("bytes") \
                or _sha256(p) != entry.get("sha256"):
            verdict.changed.append(name)
        else:
            verdict.covered += 1
    verdict.not_covered = sorted(set(present) - set(files))
    return verdict

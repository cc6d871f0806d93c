"""A run's evidence, chained: a signed manifest of its outputs' hashes (issue 23 item 6).

``turbojet run`` ends by writing ``DIR/manifest.json``: the SHA-256 and size of every file the
run wrote into its folder (recursively; not the keys, not the manifest), the names of the files
that were there before it and that it left alone, the record key's public id, and an
HMAC-SHA256 over all of it with the run's *record key*: ``DIR/record.key`` (0600, fresh per
run like the SecOC keys), or a key kept outside the folder (``turbojet run --record-key-file``).
What the run wrote is known without any clock: :func:`snapshot` lists the folder's files
(size, mtime_ns, inode) before the run starts, and a file is the run's when it is new or any
of the three changed. ``turbojet report --verify DIR`` recomputes the hashes and the HMAC and
names every file that changed, went missing, was there before the run, or is not covered
(added later, e.g. a ``report/`` folder: listed, not a failure); a manifest without
``bus.log`` and ``metrics.json`` fails.

What it shows and what not (docs/reliability.md): an edit by anyone who cannot write the
record key -- a copy of the folder passed on, an archive, a tool that rewrote
``metrics.json`` -- is found. With the key in the folder, whoever can *write* the folder can
put a new key there and re-sign: the run prints the key's id, which ``--expect-key-id``
checks; a key kept outside the folder (``--record-key-file`` for both) is not in reach of a
folder writer at all.
"""

from __future__ import annotations

import datetime
import hashlib
import hmac
import json
from dataclasses import dataclass, field
from pathlib import Path

from turbojet_shared.keys import KeyFileError, key_id, read_key_file

__all__ = ["MANIFEST", "RECORD_KEY", "REQUIRED", "UNSIGNED", "Verdict", "sign_run", "snapshot",
           "verify_run"]

MANIFEST = "manifest.json"
RECORD_KEY = "record.key"
#: never in the manifest: the keys (secrets, not evidence) and the manifest itself
UNSIGNED = frozenset({"secoc.key", "drill.key", RECORD_KEY, MANIFEST})
#: a run's evidence: a manifest without them does not verify
REQUIRED = ("bus.log", "metrics.json")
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


def snapshot(folder: Path) -> dict[str, tuple[int, int, int]]:
    """(size, mtime_ns, inode) of every file in ``folder`` now: call before the run writes."""
    out = {}
    for name, p in _files(folder).items() if folder.is_dir() else ():
        st = p.stat()
        out[name] = (st.st_size, st.st_mtime_ns, st.st_ino)
    return out


def sign_run(folder: Path, key: bytes, before: dict[str, tuple[int, int, int]] | None = None
             ) -> Path:
    """Write ``folder/manifest.json`` over the folder's files as they are now; with ``before``
    (:func:`snapshot` at the run's start) only those the run wrote -- what an earlier run or
    report left untouched is named in ``preexisting``, not signed as this run's."""
    files, pre = {}, []
    for name, p in _files(folder).items():
        st = p.stat()
        if before is not None and before.get(name) == (st.st_size, st.st_mtime_ns, st.st_ino):
            pre.append(name)
            continue
        files[name] = {"sha256": _sha256(p), "bytes": st.st_size}
    body = {"version": 1, "algorithm": "HMAC-SHA256 over the canonical JSON of this object "
            "without 'hmac' (sorted keys, no spaces)", "key_id": key_id(key),
            "signed_utc": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
            "files": files, "preexisting": pre}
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
    key_id: str = ""
    key_id_expected: str | None = None
    changed: list[str] = field(default_factory=list)
    missing: list[str] = field(default_factory=list)
    unsigned_evidence: list[str] = field(default_factory=list)  # REQUIRED not in the manifest
    preexisting: list[str] = field(default_factory=list)
    not_covered: list[str] = field(default_factory=list)
    covered: int = 0

    @property
    def key_ok(self) -> bool:
        return self.key_id_expected is None or self.key_id_expected == self.key_id

    @property
    def ok(self) -> bool:
        return (self.signature_ok and self.key_ok and not self.changed and not self.missing
                and not self.unsigned_evidence)

    def lines(self, folder: Path) -> list[str]:
        def at(name: str) -> str:  # a name with a newline must not print as two findings
            text = str(folder / name)
            return text if text.isprintable() else repr(text)

        out = []
        if not self.signature_ok:
            out.append(f"{at(MANIFEST)}: its signature does not hold (the manifest was "
                       "edited, or signed with another record key)")
        if not self.key_ok:
            out.append(f"{at(MANIFEST)}: signed with record key {self.key_id}, not the "
                       f"expected {self.key_id_expected} (a key put there after the run?)")
        out += [f"{at(n)}: changed since the run signed it" for n in self.changed]
        out += [f"{at(n)}: missing (the run signed it)" for n in self.missing]
        out += [f"{at(n)}: not in the manifest, which must sign it" for n in
                self.unsigned_evidence]
        out += [f"{at(n)}: there before the run, not its output (not signed)"
                for n in self.preexisting]
        out += [f"{at(n)}: not covered by the manifest (added after the run)"
                for n in self.not_covered]
        if self.ok:
            out.append(f"{at('')}: {self.covered} file(s) as the run signed them "
                       f"(record key {self.key_id})")
        return out


def verify_run(folder: Path, key_file: Path | None = None,
               expect_key_id: str | None = None) -> Verdict:
    """Check ``folder`` against its manifest with its record key (``key_file``, default
    ``folder/record.key``; ``expect_key_id``: the id the run printed). Raises ValueError (one
    line) when there is nothing to check against: no manifest, an unreadable one, no usable
    key."""
    mpath = folder / MANIFEST
    if not mpath.is_file():
        raise ValueError(f"{folder} holds no {MANIFEST} (not a `turbojet run` folder, or one "
                         "from before manifests)")
    try:
        manifest = json.loads(mpath.read_text())
        claimed = manifest.pop("hmac")
        files = manifest["files"]
        pre = manifest.get("preexisting", [])
        if not isinstance(files, dict) or not isinstance(claimed, str) \
                or not isinstance(pre, list):
            raise TypeError
    except (ValueError, KeyError, TypeError, AttributeError, UnicodeDecodeError):
        raise ValueError(f"{mpath} is not a manifest (unreadable JSON or no files/hmac)") from None
    kpath = key_file or folder / RECORD_KEY
    try:
        key = read_key_file(kpath, "record key file")
    except KeyFileError as exc:
        raise ValueError(str(exc)) from None
    verdict = Verdict(signature_ok=hmac.compare_digest(_mac(key, manifest), claimed),
                      key_id=key_id(key), key_id_expected=expect_key_id)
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
    verdict.unsigned_evidence = [n for n in REQUIRED if n not in files]
    verdict.preexisting = sorted(set(present) & {str(n) for n in pre})
    verdict.not_covered = sorted(set(present) - set(files) - set(verdict.preexisting))
    return verdict

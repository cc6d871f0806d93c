"""The ECU's non-volatile memory: what a restarted ECU process resumes with.

A FADEC keeps its fault memory and its learned trims across a power cycle; an ECU process
that dies and is restarted (``turbojet run --restart-ecu``, systemd's ``Restart=on-failure``)
here keeps its whole :class:`~ecu.core.EcuCore` -- the supervisor's decisions (a confirmed
loss, isolated and failed sensors, accepted biases), the learned health (the fuel-path
baseline, the component health and its covariance) and the controller -- as it was at the
last save. Restored, the core re-synchronises with the engine like after a stall
(:meth:`EcuCore.resync`: the estimators from the measurement, the decisions standing), so a
restart is no longer a cold start on a running, possibly worn or faulted engine.

Measured before this (docs/fd.md "Re-synchronisation"): a fresh core joined at a steady point
learns the health of that point only, and the next reference step raised 1-4 false alarms in
3 of 12 generated runs with wear and lags (benchmarks/gap_recovery.py); a fresh core on an
engine with a 50 % loss the previous ECU had accommodated cut the fuel by a quarter (the
overspeed regulator of the healthy engine) and then overshot.

The record (a file, written by the process shell, never by the core):

    MAGIC (8 bytes) | CMAC (16 bytes) | pickle of {"code", "plant_session", "last_k",
                                                   "saved_unix", "core"}

The CMAC is the bus key's (:meth:`KeyRing.record_mac`, label ``LABEL``) over the pickle:
nothing is unpickled that a holder of the bus key did not write (and such a holder could
command the engine anyway). It is written to a temporary file in the same folder (mode 0600)
and renamed over the old one, so a crash mid-write leaves the previous record. A record is
used only by the same ECU code (``CODE_ID``: a digest of the ``ecu`` package's sources -- an
object pickled by other code may lack what this code expects), of the same design
(configuration, reference, model), saved at most ``max_age_s`` ago (the process shell's
``state_max_age_s``), and only in the plant session it was saved in (the plant's
authenticated ``PLANT_HEARTBEAT`` Session): the ECU applies it at once -- a restarted ECU
must command at once, and the plant's heartbeat comes once a second -- and replaces it by a
fresh core if that heartbeat names another session.
"""

from __future__ import annotations

import contextlib
import os
import pickle
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ecu.core import EcuCore
from turbojet_shared.wire.secoc import KeyRing

__all__ = ["CODE_ID", "LABEL", "MAGIC", "NvmError", "Record", "design_mismatch", "load",
           "save"]

MAGIC = b"TJNVM01\n"
LABEL = b"turbojet-ecu-nvm-1"
_MAC = 16


def _code_id() -> str:
    """A digest of the ``ecu`` package's Python sources (what a pickled core is made of)."""
    import hashlib

    root = Path(__file__).resolve().parent
    h = hashlib.sha256()
    for p in sorted(root.rglob("*.py")):
        h.update(str(p.relative_to(root)).encode() + b"\0" + p.read_bytes())
    return h.hexdigest()[:16]


CODE_ID = _code_id()


class NvmError(ValueError):
    """A record that cannot be used; the message names why."""


@dataclass
class Record:
    """What the ECU saved: its core, the plant session and sample it belonged to, when."""

    core: EcuCore
    plant_session: int | None
    last_k: int | None
    saved_unix: float


def save(path: Path, keys: KeyRing, record: Record) -> int:
    """Write ``record`` to ``path`` atomically; returns its size in bytes. NvmError without
    the bus key (an unauthenticated ECU keeps no memory) or for a record that cannot be
    pickled; OSError from the file system (the previous record then stays)."""
    try:
        data = pickle.dumps({"code": CODE_ID, "plant_session": record.plant_session,
                             "last_k": record.last_k,
                             "saved_unix": record.saved_unix, "core": record.core}, protocol=5)
    except (pickle.PicklingError, AttributeError, TypeError) as exc:
        raise NvmError(f"the record cannot be saved ({type(exc).__name__}: {exc})") from None
    mac = keys.record_mac(LABEL, data)
    if mac is None:
        raise NvmError("no bus key to sign the record with")
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(MAGIC)
            f.write(mac)
            f.write(data)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    return len(MAGIC) + _MAC + len(data)


def load(path: Path, keys: KeyRing, max_age_s: float | None = None) -> Record:
    """The record at ``path``; NvmError naming why it cannot be used (unreadable, not a
    record, its CMAC wrong -- another key, a corrupt or forged file --, unpicklable, saved by
    other code, older than ``max_age_s`` or from the future)."""
    try:
        raw = Path(path).read_bytes()
    except OSError as exc:
        raise NvmError(f"cannot read {path}: {exc.strerror or exc}") from None
    if not raw.startswith(MAGIC) or len(raw) < len(MAGIC) + _MAC + 1:
        raise NvmError(f"{path} is not an ECU memory record")
    mac, data = raw[len(MAGIC):len(MAGIC) + _MAC], raw[len(MAGIC) + _MAC:]
    if keys.record_mac(LABEL, data) is None:
        raise NvmError("no bus key to check the record with")
    if not keys.record_verifies(LABEL, data, mac):
        raise NvmError(f"{path}: its CMAC does not verify (another key, or corrupt)")
    try:
        d = pickle.loads(data)  # authenticated above
        if not isinstance(d, dict) or d.get("code") != CODE_ID:
            raise NvmError(f"{path}: saved by another version of the ECU code")
        rec = Record(core=d["core"], plant_session=d["plant_session"], last_k=d["last_k"],
                     saved_unix=float(d["saved_unix"]))
    except NvmError:
        raise
    except (pickle.UnpicklingError, EOFError, AttributeError, ImportError, IndexError,
            KeyError, TypeError, ValueError) as exc:  # another version's layout
        raise NvmError(f"{path}: cannot be restored ({type(exc).__name__}: {exc})") from None
    if not isinstance(rec.core, EcuCore):
        raise NvmError(f"{path}: holds no ECU core")
    age = age_s(rec)
    if max_age_s is not None and not -5.0 <= age <= max_age_s:
        raise NvmError(f"{path}: saved {age:.1f} s ago (a record is used up to "
                       f"{max_age_s:g} s after its save)")
    return rec


def design_mismatch(saved: EcuCore, current: EcuCore) -> str | None:
    """Why ``saved`` is not a core of ``current``'s design (configuration, reference,
    design model), or None when it is."""
    if saved.config != current.config:
        return "another configuration"
    if saved.reference != current.reference:
        return "another reference schedule"
    a, b = saved.model, current.model
    for name in ("Phi", "Gamma", "C", "D", "x0", "y0"):
        if not np.array_equal(getattr(a, name), getattr(b, name)):
            return f"another design model ({name})"
    return None


def age_s(record: Record) -> float:
    """Seconds since the record was saved (wall clock)."""
    return time.time() - record.saved_unix

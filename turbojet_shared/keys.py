"""SecOC key files: reading, creating, and finding the keys of a process.

A key file holds one AES-128 key as 32 hex digits (whitespace ignored), e.g. made with
``python -c 'import secrets; print(secrets.token_hex(16))' > secoc.key`` or
``openssl rand -hex 16``. Two keys exist (see :mod:`turbojet_shared.wire.secoc`): the *bus
key* (every message) and the *drill key* (``TESTER_DRILL`` / ``PLANT_DRILL_ACK``).

Where a process finds a key, first match wins (:func:`find_key`):

1. the file named in its settings / on its command line (``--key-file``, ``--drill-key-file``;
   ECU settings ``key_file``, ``drill_key_file`` is not used by the ECU);
2. the file named by ``$TURBOJET_KEY_FILE`` / ``$TURBOJET_DRILL_KEY_FILE`` (``turbojet run``
   hands its per-run keys to its processes this way: a path, never the key, on no command line);
3. systemd credentials: ``$CREDENTIALS_DIRECTORY/turbojet-secoc.key`` /
   ``turbojet-drill.key`` (``LoadCredential=`` in the units);
4. the per-user *development key* ``${XDG_CONFIG_HOME:-~/.config}/turbojet/dev-secoc.key`` /
   ``dev-drill.key``, created on first use with mode 0600. Two processes started by hand by the
   same user thus meet; the caller logs a warning (``development_key``): a deployment names
   its own key.

Fail closed (:func:`read_key_file`, :func:`find_key`): once a key is named at 1-3 -- even by
an empty variable, or by a credential directory without the credential -- it is that key or a
:class:`KeyFileError` (one line; the processes exit 2), never the development key. A key file
must be a regular file of at most :data:`MAX_KEY_FILE_BYTES`, owned by the process's user or
root, and not accessible to group or others (the development key's own file included).
"""

from __future__ import annotations

import os
import secrets
import stat
import struct
from dataclasses import dataclass
from pathlib import Path

from turbojet_shared.wire.secoc import KEY_BYTES, KeySet

__all__ = [
    "KEY_ENV",
    "MAX_KEY_FILE_BYTES",
    "KeyFileError",
    "KeySource",
    "dev_key_path",
    "find_key",
    "key_id",
    "new_session_id",
    "read_key_file",
    "read_key_set",
    "session_tag",
    "write_key_file",
]

KEY_ENV = {"bus": "TURBOJET_KEY_FILE", "drill": "TURBOJET_DRILL_KEY_FILE"}
CREDENTIAL = {"bus": "turbojet-secoc.key", "drill": "turbojet-drill.key"}
DEV_NAME = {"bus": "dev-secoc.key", "drill": "dev-drill.key"}


class KeyFileError(ValueError):
    """A key file that is missing, unreadable or does not hold one AES-128 key in hex."""


@dataclass(frozen=True)
class KeySource:
    """A key and where it came from."""

    keys: KeySet  # one generation, or two during a rotation
    path: Path
    origin: str  # "settings", "environment", "credentials", "development"

    @property
    def key(self) -> bytes:
        """The current generation's key."""
        return self.keys.keys[self.keys.current]

    @property
    def development(self) -> bool:
        return self.origin == "development"


#: a key file holds 32 hex digits and white space; anything longer is not one (and is never
#: read whole: ``/dev/zero`` or a multi-GB file named by mistake)
MAX_KEY_FILE_BYTES = 256

_FILE_TYPES = ((stat.S_ISFIFO, "a FIFO"), (stat.S_ISCHR, "a character device"),
               (stat.S_ISBLK, "a block device"), (stat.S_ISDIR, "a directory"),
               (stat.S_ISSOCK, "a socket"))


def _kind_of(mode: int) -> str:
    return next((name for test, name in _FILE_TYPES if test(mode)), "not a regular file")


_ACL_USER_OBJ, _ACL_USER, _ACL_GROUP_OBJ, _ACL_GROUP, _ACL_MASK, _ACL_OTHER = (
    0x01, 0x02, 0x04, 0x08, 0x10, 0x20)


def _acl_entries(fd: int) -> list[tuple[int, int, int]] | None:
    """The POSIX access ACL of ``fd`` as (tag, perm, id), or None without one."""
    try:
        raw = os.getxattr(fd, "system.posix_acl_access")
    except OSError:  # no ACL, or a file system without them
        return None
    if len(raw) < 4 or (len(raw) - 4) % 8:
        return []  # unreadable: judged as a plain mode (refused if the bits say so)
    return [struct.unpack_from("<HHI", raw, off) for off in range(4, len(raw), 8)]


def _acl_reaches_only_me(entries: list[tuple[int, int, int]]) -> bool:
    """systemd's credential ACL (root's file, 0400, ``user:<service uid>:r``): besides the
    owner, at most this process's own uid may read, no group keeps a permission after the mask,
    others none."""
    mask = next((perm for tag, perm, _ in entries if tag == _ACL_MASK), 0o7)
    me = os.geteuid()
    for tag, perm, ident in entries:
        if tag == _ACL_USER and perm & mask and ident != me:
            return False
        if tag in (_ACL_GROUP_OBJ, _ACL_GROUP) and perm & mask:
            return False
        if tag == _ACL_OTHER and perm:
            return False
    return True


def read_key_file(path: str | Path, what: str = "key file", *, credential: bool = False) -> bytes:
    """The current key in ``path`` (:func:`read_key_set`)."""
    ks = read_key_set(path, what, credential=credential)
    return ks.keys[ks.current]


def read_key_set(path: str | Path, what: str = "key file", *,
                 credential: bool = False) -> KeySet:
    """The key (or its two generations, :class:`~turbojet_shared.wire.secoc.KeySet`) in
    ``path``, refused (fail closed) unless the file is one a deployment can
    trust: a regular file (never a FIFO, which would block for ever, or a device, read
    without end -- judged by its type before it is opened), at most
    :data:`MAX_KEY_FILE_BYTES`, owned by this process's user or root, and not accessible to
    group or others.

    ``credential``: a file systemd placed in ``$CREDENTIALS_DIRECTORY``. Where that file
    system has POSIX ACLs, systemd leaves the credential root's (0400) and grants the
    service's user read by an ACL entry; the mode's group bits then show the ACL's mask, not a
    group. Such a file is accepted when its ACL lets only the owner and this process's own
    user read it (no group permission after the mask, others none).

    Raises
    ------
    KeyFileError
        One line naming the file, what is wrong and what is expected.
    """
    p = Path(path)
    try:
        first = os.stat(p)  # the type before any open: a device is never opened
    except FileNotFoundError:
        raise KeyFileError(f"{what} {p} does not exist") from None
    except (OSError, ValueError) as exc:  # ValueError: a NUL byte in the path
        raise KeyFileError(f"{what} {p} cannot be read: "
                           f"{getattr(exc, 'strerror', None) or exc}") from None
    if not stat.S_ISREG(first.st_mode):
        raise KeyFileError(f"{what} {p} is {_kind_of(first.st_mode)}, not a regular file")
    try:
        # O_NONBLOCK: were it swapped for a FIFO since the stat, the open returns at once
        fd = os.open(p, os.O_RDONLY | os.O_NONBLOCK | os.O_NOCTTY | os.O_CLOEXEC)
    except FileNotFoundError:
        raise KeyFileError(f"{what} {p} does not exist") from None
    except OSError as exc:
        raise KeyFileError(f"{what} {p} cannot be read: {exc.strerror or exc}") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode) or (st.st_dev, st.st_ino) != (first.st_dev,
                                                                      first.st_ino):
            raise KeyFileError(f"{what} {p} changed while it was opened (now "
                               f"{_kind_of(st.st_mode) if not stat.S_ISREG(st.st_mode) else 'another file'})")
        if st.st_size > MAX_KEY_FILE_BYTES:
            raise KeyFileError(f"{what} {p} holds {st.st_size} bytes, more than a key file "
                               f"({2 * KEY_BYTES} hex digits, at most {MAX_KEY_FILE_BYTES} "
                               "bytes with white space)")
        if st.st_uid not in (os.geteuid(), 0):
            raise KeyFileError(f"{what} {p} is owned by uid {st.st_uid}, not by this "
                               f"process's user (uid {os.geteuid()}) or root")
        acl = _acl_entries(fd) if credential else None
        loose = (not _acl_reaches_only_me(acl) if acl
                 else st.st_mode & (stat.S_IRWXG | stat.S_IRWXO))
        if loose:
            raise KeyFileError(f"{what} {p} is accessible to group or others (mode "
                               f"{stat.S_IMODE(st.st_mode):04o}"
                               f"{', by its ACL' if acl else ''}): chmod 600 {p}")
        try:
            raw = os.read(fd, MAX_KEY_FILE_BYTES + 1)
        except OSError as exc:
            raise KeyFileError(f"{what} {p} cannot be read: {exc.strerror or exc}") from None
    finally:
        os.close(fd)
    if len(raw) > MAX_KEY_FILE_BYTES:
        raise KeyFileError(f"{what} {p} holds more than {MAX_KEY_FILE_BYTES} bytes: not a key "
                           "file")
    return _parse_key_set(raw, f"{what} {p}")


def _hex_key(text: bytes) -> bytes | None:
    try:
        key = bytes.fromhex(b"".join(text.split()).decode("ascii"))
    except (UnicodeDecodeError, ValueError):
        return None
    return key if len(key) == KEY_BYTES else None


def _parse_key_set(raw: bytes, where: str) -> KeySet:
    """One key (32 hex digits: generation 0), or one or two lines ``G: <32 hex digits>``
    (G 0..3, distinct; the last line the current generation)."""
    lines = [ln.strip() for ln in raw.splitlines() if ln.strip()]
    if not any(b":" in ln for ln in lines):
        key = _hex_key(raw)
        if key is None:
            text = b"".join(raw.split())
            raise KeyFileError(f"{where} must hold {2 * KEY_BYTES} hex digits (one AES-128 "
                               f"key), found {len(text)} characters that are not that")
        return KeySet({0: key}, 0)
    keys: dict[int, bytes] = {}
    current = -1
    for ln in lines:
        head, _, body = ln.partition(b":")
        key = _hex_key(body)
        gen = head.strip().decode("ascii", "replace")
        if key is None or gen not in ("0", "1", "2", "3") or int(gen) in keys:
            raise KeyFileError(f"{where}: each line must be 'G: <{2 * KEY_BYTES} hex digits>' "
                               "with a generation G of 0..3, each once (the last line is the "
                               "current key)")
        keys[current := int(gen)] = key
    if len(keys) > 2:
        raise KeyFileError(f"{where} holds {len(keys)} generations: at most two (the old and "
                           "the new while a rotation goes on)")
    return KeySet(keys, current)


def write_key_file(path: str | Path, key: bytes | None = None) -> bytes:
    """Create ``path`` (mode 0600, must not exist) holding ``key`` (default: a fresh random
    key); returns the key."""
    key = secrets.token_bytes(KEY_BYTES) if key is None else key
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w", encoding="ascii") as f:
        f.write(key.hex() + "\n")
    return key


def dev_key_path(kind: str = "bus") -> Path:
    base = os.environ.get("XDG_CONFIG_HOME") or str(Path.home() / ".config")
    return Path(base) / "turbojet" / DEV_NAME[kind]


def _dev_key(kind: str) -> KeySource:
    path = dev_key_path(kind)
    try:
        _make_dev_key(path)
    except OSError as exc:  # XDG_CONFIG_HOME=/dev/null, a read-only home, ...
        raise KeyFileError(f"development {kind} key {path} cannot be made: "
                           f"{exc.strerror or exc} (name a key file)") from None
    return KeySource(read_key_set(path, f"development {kind} key"), path, "development")


def _make_dev_key(path: Path) -> None:
    if not os.path.lexists(path):
        path.parent.mkdir(parents=True, exist_ok=True, mode=0o700)
        tmp = path.with_name(f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}")
        write_key_file(tmp)
        try:
            os.link(tmp, path)  # atomic; a process that lost the race reads the winner's
        except FileExistsError:
            pass
        finally:
            tmp.unlink(missing_ok=True)


def find_key(kind: str, explicit: str | Path | None = None) -> KeySource:
    """The ``kind`` ("bus" or "drill") key of this process, in the order of the module
    docstring. Fails closed: a key a deployment names -- a file in the settings or on the
    command line, ``$TURBOJET_KEY_FILE`` (set, even empty), or a ``$CREDENTIALS_DIRECTORY``
    -- is that key or a :class:`KeyFileError`, never the development key."""
    if kind not in KEY_ENV:
        raise ValueError(f"key kind must be 'bus' or 'drill', got {kind!r}")
    what = f"{kind} key file"
    if explicit is not None:
        if str(explicit).strip() in ("", "."):  # (Path("") is ".")
            raise KeyFileError(f"{what}: an empty path was named; name the file or leave the "
                               "setting out")
        return KeySource(read_key_set(explicit, what), Path(explicit), "settings")
    var = KEY_ENV[kind]
    env = os.environ.get(var)
    if env is not None:
        if env.strip() == "":
            raise KeyFileError(f"${var} is set but empty: name the {kind} key file in it, or "
                               "unset it")
        return KeySource(read_key_set(env, f"{what} (${var})"), Path(env), "environment")
    creds = os.environ.get("CREDENTIALS_DIRECTORY")
    if creds is not None:
        missing = KeyFileError(f"{what}: $CREDENTIALS_DIRECTORY ({creds[:200] or 'empty'}) "
                               f"holds no {CREDENTIAL[kind]} (the unit needs LoadCredential="
                               f"{CREDENTIAL[kind]}:...)")
        if creds.strip() == "":
            raise missing
        path = Path(creds) / CREDENTIAL[kind]
        try:
            key = read_key_set(path, f"{what} (systemd credential)", credential=True)
        except KeyFileError as exc:
            raise (missing if str(exc).endswith("does not exist") else exc) from None
        return KeySource(key, path, "credentials")
    return _dev_key(kind)


def log_key(log, source: KeySource, kind: str) -> None:
    """Log where a key came from (never the key); a warning for the development key."""
    if source.development:
        log.warning("development_key", kind=kind, path=str(source.path),
                    hint=f"a deployment names its own key ({KEY_ENV[kind]}, --key-file or "
                    f"systemd LoadCredential={CREDENTIAL[kind]}:...)")
    else:
        log.info("key_loaded", kind=kind, origin=source.origin, path=str(source.path))


def key_id(key: bytes) -> str:
    """A key's public name: 16 hex digits of HMAC-SHA256(key, "turbojet key id"). It says
    which key a sender held (audit records, logs) and reveals nothing of the key."""
    import hashlib
    import hmac

    return hmac.new(key, b"turbojet key id", hashlib.sha256).hexdigest()[:16]


def new_session_id(tagged: bool = False) -> int:
    """A random non-zero 24-bit identifier of one process run (heartbeat ``Session``); with
    ``tagged`` one whose :func:`session_tag` is not 0 either (an ECU's: its commands carry
    the tag)."""
    while True:
        session = 1 + secrets.randbelow((1 << 24) - 1)
        if not tagged or session_tag(session):
            return session


def session_tag(session: int) -> int:
    """The low 8 bits of a ``Session``: what ``ECU_FUEL_CMD.SessionTag`` and
    ``PLANT_CONTROL`` carry to say which ECU sent or is obeyed (0: none)."""
    return int(session) & 0xFF


def load_keyring(bus_file=None, drill_file=None, *, bus: bool = True, drill: bool = False,
                 log=None, node: str | None = None):
    """A :class:`~turbojet_shared.wire.secoc.KeyRing` with the keys this process needs
    (found with :func:`find_key`, logged with :func:`log_key`), sealing only ``node``'s
    messages. Raises KeyFileError."""
    from turbojet_shared.wire.secoc import KeyRing

    sources = {}
    if bus:
        sources["bus"] = find_key("bus", bus_file)
    if drill:
        sources["drill"] = find_key("drill", drill_file)
    if log is not None:
        for kind, src in sources.items():
            log_key(log, src, kind)
    return KeyRing(sources["bus"].keys if bus else None,
                   sources["drill"].keys if drill else None, node=node)

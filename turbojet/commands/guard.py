"""One line, not a traceback, for the errors of the wire layer in the ``turbojet`` commands:
a bad DBC, a bad key file, an unknown ``TURBOJET_*`` variable become the ScenarioError that
``turbojet.cli`` prints as ``turbojet: ...`` with exit code 2."""

from __future__ import annotations

import functools
from collections.abc import Callable

from turbojet_shared.environ import environment_error
from turbojet_shared.keys import KeyFileError
from turbojet_shared.scenario import ScenarioError
from turbojet_shared.wire.codec import DbcError

__all__ = ["guarded"]


def guarded(fn: Callable[..., int]) -> Callable[..., int]:
    @functools.wraps(fn)
    def wrapper(*args, **kwargs) -> int:
        if (env_error := environment_error()) is not None:
            raise ScenarioError(env_error)
        try:
            return fn(*args, **kwargs)
        except (DbcError, KeyFileError) as exc:
            raise ScenarioError(str(exc)) from None

    return wrapper

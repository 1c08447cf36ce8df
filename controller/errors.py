"""The project's one user-error type: a problem with what the user gave (a file, a value, a setting), or a
run that cannot start. The command line prints it as one line, ``vrfb-ems COMMAND: message``, and exits
with its `exit_code`; domain errors are turned into it at the command's edge (`as_user_error`)."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

MAX_MESSAGE = 240  # characters: a message never repeats a huge input


def one_line(text: object, limit: int = MAX_MESSAGE) -> str:
    """`text` on one line, cut to `limit` characters."""
    one = " ".join(str(text).split())
    return one if len(one) <= limit else one[: limit - 5] + "[...]"


class UserError(Exception):
    """Printed as one line by the command line, which exits with `exit_code` (2: bad input)."""

    def __init__(self, message: object, exit_code: int = 2) -> None:
        super().__init__(one_line(message))
        self.exit_code = exit_code


@contextlib.contextmanager
def as_user_error(*kinds: type[BaseException], exit_code: int = 2) -> Iterator[None]:
    """Turn the domain errors `kinds` raised inside into a `UserError` (raised from the original)."""
    try:
        yield
    except UserError:
        raise
    except kinds as exc:
        raise UserError(exc, exit_code) from exc

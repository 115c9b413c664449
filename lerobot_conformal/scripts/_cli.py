"""What every CLI of ours does with a bad input: one line that says what is wrong and exit 2.

The root cause is printed (draccus wraps a config's own ValueError in two ParsingErrors);
the traceback only with LEROBOT_CONFORMAL_DEBUG=1.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Callable

import draccus

USER_ERRORS = (ValueError, FileNotFoundError, FileExistsError, RuntimeError, draccus.utils.ParsingError)


def root_cause(error: BaseException) -> BaseException:
    """The error under draccus's ParsingError wrappers (our own messages stay whole)."""
    while (
        isinstance(error, draccus.utils.ParsingError) and (error.__cause__ or error.__context__) is not None
    ):
        error = error.__cause__ or error.__context__
    return error


def run_readably(main: Callable[[], None]) -> None:
    """Call `main` (a draccus-wrapped CLI entry); a user error becomes `error: ...`, exit 2."""
    try:
        main()
    except USER_ERRORS as error:
        if os.environ.get("LEROBOT_CONFORMAL_DEBUG"):
            raise
        cause = root_cause(error)
        print(f"error: {cause}", file=sys.stderr)
        print("(set LEROBOT_CONFORMAL_DEBUG=1 for the traceback)", file=sys.stderr)
        sys.exit(2)

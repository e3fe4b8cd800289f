"""Error types shared by every stage.

``DataError`` is bad input (a missing file, a malformed JSON, a viewpoint not in the graph): its
message names the file or item and says what to do. The CLI prints it as one line and exits 2.
``ConfigError`` is a config that cannot be used; it lives here, below ``config_lib``,
``config_checks`` and ``configs/``, so that each of them can raise it without importing another.
"""

from __future__ import annotations

import errno
import os

# a full disk, a quota or a file-size limit (ulimit -f): the errnos, and their texts, which
# array_record, tensorstore and orbax pass on inside RuntimeError / ValueError messages
NO_SPACE_ERRNOS = frozenset(
    getattr(errno, n) for n in ("ENOSPC", "EFBIG", "EDQUOT") if hasattr(errno, n)
)
NO_SPACE_TEXTS = tuple(os.strerror(n) for n in sorted(NO_SPACE_ERRNOS))


class DataError(ValueError):
    """Bad input data; the message names the offending file/item and the fix."""


class ConfigError(ValueError):
    """A config that cannot be used; the message says what to change."""


class LaunchError(RuntimeError):
    """A multi-process run that cannot start (bad ``BEVBERT_*`` launch variables, an
    unreachable coordinator); the CLI prints it as one line and exits 2."""


class Preempted(RuntimeError):
    """A run that a preemption stopped after its checkpoint was saved; the message says how to
    resume. The CLI prints it as one line and exits 75 (EX_TEMPFAIL: run it again)."""

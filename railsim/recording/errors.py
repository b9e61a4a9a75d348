"""The errors and warnings of the log readers: one line each, naming the file."""

from __future__ import annotations


class LogError(Exception):
    """A log that cannot be read: missing, empty, not MCAP, corrupt, or in an unknown encoding.

    The message is one line and names the file and the problem.
    """


class LogTruncatedWarning(UserWarning):
    """The log has no footer (the run was killed); only its complete chunks were read."""


class LogTimingWarning(UserWarning):
    """A topic's sample times are duplicated or go back (or, in :func:`export_table`, a gap).

    The samples are returned anyway, sorted by time; the message names the topic and the time.
    """


class LogDecodeWarning(UserWarning):
    """A channel is decoded the slow way (the official decoder, message by message) because
    the fast reader could not vouch for its layout; the values are the same."""

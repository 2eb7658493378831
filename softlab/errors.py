"""Errors a user can see.

Every failure a person can cause or meet (a bad file, a wrong option, a lost device) is a
:class:`SoftlabError` with a one-line message. The CLI prints ``softlab: error: <message>`` on
stderr and exits with the error's ``exit_code``; it never prints a traceback unless ``--debug``.
"""

from __future__ import annotations


class SoftlabError(Exception):
    """Base class: a one-line message a person can act on."""

    exit_code = 2


class BadInput(SoftlabError):
    """The user's input is wrong: a file, an option, a URL, a target. Exit code 2."""

    exit_code = 2


class RigError(BadInput):
    """A rig description is unknown or malformed."""


class SessionFileError(BadInput):
    """A session file is missing, not HDF5, truncated or not a softlab session."""


class OutputExists(BadInput):
    """The output file exists and ``--force`` was not given."""


class DeviceError(SoftlabError):
    """The device failed during a run: cannot open, no banner, lost, watchdog. Exit code 3."""

    exit_code = 3


class DeviceLost(DeviceError):
    """The device stopped answering or the link closed mid-run."""


class EndOfReplay(DeviceLost):
    """A recorded byte stream has no more data: the replay ended (not a failure)."""


class ProtocolError(DeviceError):
    """The board replied something the protocol does not allow, or an error reply."""


class LimitError(BadInput):
    """An actuator command or a planned target lies outside the rig's limits."""


class OutputInUse(OutputExists):
    """The output (or its partial file) is held by another softlab process: never touched."""


class DiskFull(SoftlabError):
    """The disk (or the process's file-size limit) has no room for the session. Exit code 3."""

    exit_code = 3

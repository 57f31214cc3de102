"""The base of every error CoMani raises for a user's mistake (a bad argument, a missing or
corrupt file, a run that cannot start).

The CLI prints a :class:`CoManiError` as one line (``Error: <message>``, exit code 2) and lets
anything else keep its traceback, because anything else is a bug. Subclasses keep the builtin
base their callers catch (``class DatasetError(CoManiError, ValueError)``), so ``except
ValueError`` still works. The message is the whole user interface: one line naming the problem
and the fix.
"""

from __future__ import annotations


class CoManiError(Exception):
    """A user-facing error: the message says what is wrong and how to fix it."""

    def __str__(self) -> str:
        # A KeyError subclass would otherwise print its message quoted, as repr().
        if isinstance(self, KeyError) and len(self.args) == 1:
            return str(self.args[0])
        return super().__str__()


class CoManiValueError(CoManiError, ValueError):
    """A bad value a user gave (an option, a task, a file's contents)."""


class CoManiLookupError(CoManiError, LookupError):
    """A name a user gave that does not exist (a task, a policy, a config)."""


class CoManiFileNotFoundError(CoManiError, FileNotFoundError):
    """A file or directory a user named (a dataset, a checkpoint) that does not exist."""

"""Choice types and help texts built from CoMani's registries, so that a new suite, split,
camera or perception form appears in every command's ``--help`` without editing its text.

Only light modules are read here (``comani --help`` and ``comani tasks`` must stay fast); the
names that live in heavy modules (record modes, backends, sweep settings, samplings, training
configs) are written out in the commands, and ``tests/test_cli.py`` checks them against their
registries.
"""

from __future__ import annotations

from collections.abc import Iterable
from enum import Enum

from comani.sim.perception_spec import CAMERA_ALIASES, VALID_FORMS
from comani.tasks import Split, Suite


def or_list(names: Iterable[str]) -> str:
    """``["mod", "act", "seq"]`` -> ``"mod, act or seq"``."""
    items = list(names)
    return items[0] if len(items) == 1 else f"{', '.join(items[:-1])} or {items[-1]}"


#: ``--suite`` choices: one member per :class:`~comani.tasks.Suite`, named by its value.
SuiteChoice = Enum("SuiteChoice", {suite.value: suite.value for suite in Suite}, type=str)
#: ``--split`` choices: one member per :class:`~comani.tasks.Split`.
SplitChoice = Enum("SplitChoice", {split.value: split.value for split in Split}, type=str)

#: "mod, act or seq", for the commands that take ``--suite`` as text.
SUITE_NAMES = or_list(suite.value for suite in Suite)
#: The short camera names, in the order perception reports them ("shoulder, front, wrist").
CAMERA_NAMES = ", ".join(CAMERA_ALIASES)
#: What ``--perception`` accepts (the same words as the error for a bad one).
PERCEPTION_FORMS = VALID_FORMS

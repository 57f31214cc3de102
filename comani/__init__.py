"""CoMani: a benchmark for compositional robot manipulation (does the policy follow the
instruction, or a visual shortcut?)."""

__version__ = "0.1.0"

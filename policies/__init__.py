"""Policies that plug into CoMani through :mod:`comani.protocol`."""

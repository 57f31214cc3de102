"""The paper's published numbers (Tables II-V), shipped as package data.

The CSVs live in ``comani/data/reference`` (with a README giving the evidence per row) and are
read through :mod:`importlib.resources`, so they work from an installed wheel as well as from a
source checkout.
"""

from __future__ import annotations

import functools
from importlib import resources

import pandas as pd

from comani.errors import CoManiFileNotFoundError


def load_reference(table: str | None = None) -> pd.DataFrame:
    """The paper's Tables II-V as tidy rows (values in percent, exactly as printed).

    ``paper_index`` is a nullable integer (empty for aggregate cells such as ``mean_id``).
    """
    frame = _reference_frame().copy()  # a (lazy) copy: callers may modify theirs
    if table is not None:
        frame = frame[frame["table"] == table].reset_index(drop=True)
    return frame


@functools.cache
def _reference_frame() -> pd.DataFrame:
    folder = resources.files("comani") / "data" / "reference"
    files = sorted((f for f in folder.iterdir() if f.name.startswith("table")
                    and f.name.endswith(".csv")), key=lambda f: f.name)
    if not files:
        raise CoManiFileNotFoundError(f"no reference tables in {folder}; this CoMani installation "
                                      "lacks its package data, reinstall it")
    frames = []
    for file in files:
        with file.open("r", encoding="utf-8") as handle:
            frames.append(pd.read_csv(handle, dtype=str, keep_default_na=False))
    frame = pd.concat(frames, ignore_index=True)
    return frame.assign(
        paper_index=pd.to_numeric(frame["paper_index"].replace("", None)).astype("Int64"),
        value=frame["value"].astype(float),
    )

"""Every relative link in the Markdown docs points at a file that exists and, when it names a
section, at a heading that exists there (GitHub's anchors): results and docs cite each other by
section, and a renamed heading must not leave a reader at a dead link."""

from __future__ import annotations

import re
import subprocess
from functools import cache
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
LINK = re.compile(r"(?<!!)\[[^\]]*\]\(([^)\s]+)\)")
IMAGE = re.compile(r"!\[[^\]]*\]\(([^)\s]+)\)")
HEADING = re.compile(r"^(#{1,6})\s+(.*?)\s*#*\s*$")
FENCE = re.compile(r"^\s*(```|~~~)")


def tracked_markdown() -> list[Path]:
    """The Markdown files git tracks (vendored and generated trees left out)."""
    out = subprocess.run(["git", "ls-files", "*.md"], cwd=REPO, capture_output=True, text=True,
                         check=True).stdout.split()
    return [REPO / p for p in out]


def github_slug(heading: str) -> str:
    """GitHub's anchor for a heading: lower case, markup and punctuation dropped (hyphens and
    underscores kept), spaces to hyphens."""
    text = re.sub(r"\[([^\]]*)\]\([^)]*\)", r"\1", heading)  # a link keeps its text
    text = text.replace("`", "").replace("*", "").lower()
    text = re.sub(r"[^\w\- ]", "", text)
    return text.replace(" ", "-")


def _lines_outside_code(path: Path) -> list[str]:
    lines, fenced = [], False
    for line in path.read_text(encoding="utf-8").splitlines():
        if FENCE.match(line):
            fenced = not fenced
            continue
        if not fenced:
            lines.append(line)
    return lines


@cache
def anchors(path: Path) -> frozenset[str]:
    """Every heading anchor of ``path``, with GitHub's -1, -2 ... suffixes for repeats."""
    seen: dict[str, int] = {}
    out = set()
    for line in _lines_outside_code(path):
        match = HEADING.match(line)
        if not match:
            continue
        slug = github_slug(match.group(2))
        count = seen.get(slug, 0)
        out.add(slug if count == 0 else f"{slug}-{count}")
        seen[slug] = count + 1
    return frozenset(out)


def _shown(path: Path) -> str:
    return str(path.relative_to(REPO)) if path.is_relative_to(REPO) else path.name


def broken_links(path: Path) -> list[str]:
    """``path``'s relative links (and images) whose file or section does not exist."""
    problems = []
    text = re.sub(r"`[^`\n]*`", "", "\n".join(_lines_outside_code(path)))  # code spans
    for target in [*LINK.findall(text), *IMAGE.findall(text)]:  # a link text may wrap
        if re.match(r"^[a-z][a-z0-9+.-]*:", target):  # http:, mailto:, ...
            continue
        file_part, _, anchor = target.partition("#")
        linked = (path.parent / file_part).resolve() if file_part else path
        if not linked.exists():
            problems.append(f"{target}: no file {_shown(linked)}")
        elif anchor and linked.suffix == ".md" and anchor not in anchors(linked):
            problems.append(f"{target}: no heading with anchor #{anchor} in "
                            f"{_shown(linked)}")
    return problems


def test_slugs_follow_github() -> None:
    assert github_slug("Batched evaluation for GPU policies: `--envs-per-worker N`") == (
        "batched-evaluation-for-gpu-policies---envs-per-worker-n")
    assert github_slug("Perception v2 (issue #15): measured; the retrained model is above") == (
        "perception-v2-issue-15-measured-the-retrained-model-is-above")
    assert github_slug("CbF, DP3 and Point Policy on CoMani-Act (trained on Act ID only)") == (
        "cbf-dp3-and-point-policy-on-comani-act-trained-on-act-id-only")


def test_a_renamed_heading_is_a_broken_link(tmp_path: Path) -> None:
    (tmp_path / "other.md").write_text("# Other\n\n## Kept\n", encoding="utf-8")
    doc = tmp_path / "doc.md"
    doc.write_text("# Title\n\n## Old name\n\nsee [there](#old-name), [gone](#new-name),\n"
                   "[file](other.md#kept), [moved](other.md#moved), [missing](no-such.md)\n\n"
                   "```\n[x](#in-code)\n```\n", encoding="utf-8")
    assert broken_links(doc) == ["#new-name: no heading with anchor #new-name in doc.md",
                                 "other.md#moved: no heading with anchor #moved in other.md",
                                 "no-such.md: no file no-such.md"]


@pytest.mark.parametrize("path", tracked_markdown(), ids=lambda p: str(p.relative_to(REPO)))
def test_relative_links_resolve(path: Path) -> None:
    problems = broken_links(path)
    assert not problems, f"{path.relative_to(REPO)}: " + "; ".join(problems)

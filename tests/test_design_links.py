"""The design lives in the repository (docs/design.md): every link to a docs page's heading, from code, configs
or docs, names a heading that exists, and nothing points outside the repository, where a clone has nothing."""

from __future__ import annotations

import os
import re
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
TEXT_SUFFIXES = {".py", ".md", ".yaml", ".yml", ".toml", ".sh", ".sbatch", ".json", ".cfg", ".txt"}
SKIP = {".git", ".venv", "runs", "data", ".pytest_cache", "__pycache__", "wandb"}
# docs/engine.md#content-digests in code; (engine.md#content-digests) or (../README.md#resume) inside docs/
LINK = re.compile(r"((?:\.\./)?(?:docs/)?[\w.-]+\.md)#([\w-]+)")
# Design pages this design must cover (issue 32: streams, the mask, the curriculum, SPMD-safe steps,
# checkpoint layout, data format, and one paragraph per package).
REQUIRED = ("streams", "masked-joint-self-attention", "stage-i-curriculum", "the-spmd-rule", "checkpoints",
            "shard-format", "packages-and-their-imports")


def text_files() -> list[Path]:
    """The project's text files (this one aside: its examples are not links)."""
    files = []
    for root, dirs, names in os.walk(REPO):
        dirs[:] = [d for d in dirs if d not in SKIP and not d.endswith(".egg-info")]
        files += [Path(root) / n for n in names if Path(n).suffix in TEXT_SUFFIXES or n in ("Makefile", "run")]
    return sorted(f for f in files if f != Path(__file__))


def slug(heading: str) -> str:
    """GitHub's anchor of a Markdown heading: lower case, punctuation dropped, spaces as hyphens."""
    text = re.sub(r"[^\w\- ]", "", heading.strip().lower())
    return text.replace(" ", "-")


def anchors(page: Path) -> set[str]:
    """Every heading anchor of a Markdown page (fenced code skipped; repeats get -1, -2 as on GitHub)."""
    found, seen, fenced = set(), {}, False
    for line in page.read_text().splitlines():
        if line.lstrip().startswith("```"):
            fenced = not fenced
            continue
        match = re.match(r"#{1,6} (.+)", line)
        if fenced or not match:
            continue
        base = slug(match.group(1))
        count = seen.get(base, 0)
        seen[base] = count + 1
        found.add(base if count == 0 else f"{base}-{count}")
    return found


def target(source: Path, link: str) -> Path:
    if link.startswith("docs/"):
        return REPO / link
    return (source.parent / link).resolve() if source.parent.name == "docs" or link.startswith("../") \
        else REPO / link


def test_the_slug_follows_github():
    assert slug("The SPMD rule") == "the-spmd-rule"
    assert slug("Stage I curriculum (`configs/stage1_paper.yaml`)") == "stage-i-curriculum-configsstage1_paperyaml"
    assert slug("Facts measured on the 2-core machine") == "facts-measured-on-the-2-core-machine"


def test_every_heading_link_names_a_heading_that_exists():
    broken, checked, pages = [], 0, {}
    for source in text_files():
        for number, line in enumerate(source.read_text(errors="replace").splitlines(), 1):
            for link, anchor in LINK.findall(line):
                page = target(source, link)
                if not page.is_file():
                    broken.append(f"{source.relative_to(REPO)}:{number}: {link} does not exist")
                    continue
                if anchor not in pages.setdefault(page, anchors(page)):
                    broken.append(f"{source.relative_to(REPO)}:{number}: {link} has no heading #{anchor}")
                checked += 1
    assert broken == []
    assert checked > 40  # the scan sees the links (the code cites the design by heading)


def test_nothing_points_outside_the_repository():
    outside = [f"{path.relative_to(REPO)}:{number}" for path in text_files()
               for number, line in enumerate(path.read_text(errors="replace").splitlines(), 1)
               if "../shared" in line or re.search(r"DESIGN(\.md| section)", line)]
    assert outside == []


def test_the_design_page_covers_the_shared_decisions():
    assert set(REQUIRED) <= anchors(REPO / "docs" / "design.md")

"""What a maintainer reads stays current: the code carries no dates or issue numbers, the README stays short
and its links resolve, and bench/RESULTS.md holds only what the suites write (plus labelled hand measurements).

Dated figures, readings of a run and comparisons between revisions belong in bench/HISTORY.md; comments and
schema descriptions say why, and point to a RESULTS.md section by name where a figure justifies a choice.
"""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
README_LIMIT = 12 * 1024  # bytes

DATE = re.compile(r"20[0-9][0-9]-[01][0-9]-")
ISSUE = re.compile(r"issue [0-9]", re.IGNORECASE)
SKIP_DIRS = {"__pycache__", "_aot"}


def _text_files(top: Path):
    for path in sorted(top.rglob("*")):
        if not path.is_file() or SKIP_DIRS & set(path.relative_to(top).parts):
            continue
        try:
            yield path, path.read_text(encoding="utf-8")
        except UnicodeDecodeError:  # compiled modules, images, .npy data
            continue


def test_renderer_and_service_carry_no_dates_or_issue_numbers():
    found = []
    for top in ("renderer", "service"):
        for path, text in _text_files(ROOT / top):
            for n, line in enumerate(text.splitlines(), 1):
                if DATE.search(line) or ISSUE.search(line):
                    found.append(f"{path.relative_to(ROOT)}:{n}: {line.strip()[:100]}")
    assert not found, "dates and issue numbers go stale; say why instead (figures: bench/RESULTS.md):\n" + "\n".join(found)


def test_the_patterns_catch_what_they_are_for():
    # the check above can fail: these are the kinds of lines it exists to stop
    assert DATE.search("# measured 2026-12-18 on the EPYC VM")
    assert ISSUE.search("(see the report of Issue 13, item 11)")
    assert not DATE.search("NOISE_BOUND = 1.11  # within +-1.04") and not ISSUE.search("an issue with 8 tiles")


def test_readme_is_short():
    size = (ROOT / "README.md").stat().st_size
    assert size < README_LIMIT, f"README.md is {size} bytes, over {README_LIMIT}: move the detail to docs/"


def test_readme_links_and_images_resolve():
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    targets = re.findall(r"\]\(([^)\s]+)\)", text)
    assert targets, "README.md links nothing"
    missing = [t for t in targets
               if not re.match(r"[a-z]+://|#|mailto:", t) and not (ROOT / t.split("#")[0]).exists()]
    assert not missing, f"README.md links files that do not exist: {missing}"


def test_results_hold_suite_sections_and_labelled_hand_measurements_only():
    text = (ROOT / "bench" / "RESULTS.md").read_text(encoding="utf-8")
    blocks = re.findall(r"<!-- suite:([\w-]+) -->\n(.*?)<!-- /suite:\1 -->", text, re.S)
    assert blocks, "bench/RESULTS.md has no suite sections"
    for name, body in blocks:
        # the header bench/common.py write_section stamps: the suite's heading, then its command and date
        assert body.startswith(f"## {name}\n\n`python -m bench {name}"), f"section {name} lost its generated header"
    outside = re.sub(r"<!-- suite:([\w-]+) -->.*?<!-- /suite:\1 -->", "", text, flags=re.S)
    for heading in re.findall(r"^## .*$", outside, re.M):
        assert heading.endswith("(measured by hand)"), (
            f"{heading!r} is outside every suite section and not labelled as measured by hand: "
            "history belongs in bench/HISTORY.md")
    for part in re.split(r"^## ", outside, flags=re.M)[1:]:
        assert re.search(r"`[^`]*(\.sh|python -m |tessera )[^`]*`", part), (
            f"hand-measured section {part.splitlines()[0]!r} does not say the command that measured it")

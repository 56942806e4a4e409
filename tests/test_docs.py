"""The documentation: a short README that starts with the two commands, links that resolve, no path outside.

The link checker reads `[text](path#anchor)` and `![alt](path)` outside code,
ignores web and mail links, and resolves a `#anchor` into a Markdown file to
one of its headings by GitHub's rule (lowercase; punctuation other than `-`
and `_` dropped; spaces to `-`; a repeated heading gets `-1`, `-2`, ...).
"""

import re
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
README_MAX_LINES = 210
# written in two parts, so that this file does not contain what it forbids
FORBIDDEN = ("../" + "shared", "MODEL" + ".md")

FENCE = re.compile(r"^\s*(```|~~~)")
LINK = re.compile(r"!?\[(?P<text>(?:[^\[\]]|\[[^\[\]]*\])*)\]\((?P<target><[^>]*>|[^()\s]+)(?:\s+\"[^\"]*\")?\)")
HEADING = re.compile(r"^(#{1,6})\s+(?P<text>.+?)\s*#*\s*$")
EXTERNAL = re.compile(r"^(?:[a-z][a-z0-9+.-]*:|//)", re.IGNORECASE)  # http:, https:, mailto:, ...


def doc_files() -> list[Path]:
    return [README, *sorted((ROOT / "docs").glob("*.md")), *sorted(ROOT.glob("src/*/SCHEMAS.md"))]


def prose_lines(text: str) -> list[tuple[int, str]]:
    """(line number, line) outside fenced code blocks, with inline code spans blanked."""
    out, fenced = [], False
    for no, line in enumerate(text.splitlines(), 1):
        if FENCE.match(line):
            fenced = not fenced
            continue
        if not fenced:
            out.append((no, re.sub(r"(`+)(?:(?!\1).)+?\1", lambda m: " " * len(m.group(0)), line)))
    return out


def links(text: str) -> list[tuple[int, str]]:
    """(line number, target) of every inline link and image outside code."""
    return [(no, m.group("target").strip("<>")) for no, line in prose_lines(text) for m in LINK.finditer(line)]


def anchor(heading: str) -> str:
    """GitHub's anchor of a heading's text."""
    text = LINK.sub(lambda m: m.group("text"), heading)  # a link in a heading counts by its text
    text = text.strip().lower()
    text = "".join(c for c in text if c.isalnum() or c in "-_ ")
    return text.replace(" ", "-")


def anchors(text: str) -> set[str]:
    """Every heading anchor of a Markdown text, repeated headings numbered as GitHub numbers them."""
    seen: dict[str, int] = {}
    found = set()
    fenced = False
    for line in text.splitlines():
        if FENCE.match(line):
            fenced = not fenced
            continue
        m = None if fenced else HEADING.match(line)
        if m:
            a = anchor(m.group("text"))
            n = seen.get(a, 0)
            seen[a] = n + 1
            found.add(a if n == 0 else f"{a}-{n}")
    return found


def broken_links(path: Path, root: Path = ROOT) -> list[str]:
    """What is wrong with the relative links of one Markdown file: missing files, missing headings, outside paths."""
    problems = []
    text = path.read_text(encoding="utf-8")
    for no, target in links(text):
        if EXTERNAL.match(target):
            continue
        where = f"{path.relative_to(root)}:{no}: {target}"
        file_part, _, frag = target.partition("#")
        dest = (path.parent / file_part).resolve() if file_part else path
        if root.resolve() not in (dest, *dest.parents):
            problems.append(f"{where}: outside the repository")
            continue
        if not dest.exists():
            problems.append(f"{where}: no such file")
            continue
        if frag and dest.suffix == ".md":
            if frag not in anchors(dest.read_text(encoding="utf-8")):
                problems.append(f"{where}: no heading #{frag} in {dest.relative_to(root.resolve())}")
    return problems


def repository_files() -> list[Path]:
    """The files git tracks, and the new ones it does not ignore."""
    if shutil.which("git") is None or not (ROOT / ".git").exists():
        pytest.skip("not a git checkout")
    out = subprocess.run(["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"], cwd=ROOT,
                         capture_output=True, check=True).stdout
    return [ROOT / name for name in out.decode().split("\0") if name and (ROOT / name).is_file()]


def files_mentioning(files: list[Path], needles=FORBIDDEN) -> list[str]:
    found = []
    for f in files:
        data = f.read_bytes()
        found += [f"{f}: {n}" for n in needles if n.encode() in data]
    return found


# -- the repository's documentation ---------------------------------------------------


def test_the_readme_is_short():
    lines = README.read_text(encoding="utf-8").splitlines()
    assert len(lines) <= README_MAX_LINES, f"README.md has {len(lines)} lines, at most {README_MAX_LINES}"


def test_the_readme_starts_with_make_run_and_make_test():
    lines = README.read_text(encoding="utf-8").splitlines()
    assert lines[0].startswith("# ")
    body = [line for line in lines[1:] if line.strip()]
    assert body[0].strip() == "```sh", "the first thing after the title is a ```sh block"
    block = body[1:body.index("```")]
    assert block[0].startswith("make run ") and block[1].startswith("make test "), block


@pytest.mark.parametrize("path", doc_files(), ids=lambda p: str(p.relative_to(ROOT)))
def test_every_relative_link_resolves(path):
    assert broken_links(path) == []


def test_no_file_refers_outside_the_repository():
    assert files_mentioning(repository_files()) == []


# -- the checkers themselves ----------------------------------------------------------


def test_anchors_follow_githubs_rule():
    assert anchor("The main job") == "the-main-job"
    assert anchor("Against the paper's findings") == "against-the-papers-findings"
    assert anchor("8.4 Terminal cost-to-go and clearance bounds as built") == \
        "84-terminal-cost-to-go-and-clearance-bounds-as-built"
    assert anchor("Trajectory files (`runs/*.npz`)") == "trajectory-files-runsnpz"
    assert anchor("The whole suite: `mfd-suite`") == "the-whole-suite-mfd-suite"
    assert anchor("`mfd/state@2`: simulator → coordinator") == "mfdstate2-simulator--coordinator"
    assert anchors("# A\n## A\n```\n# not a heading\n```\n## B\n") == {"a", "a-1", "b"}


def test_the_link_checker_finds_what_is_broken(tmp_path):
    (tmp_path / "docs").mkdir()
    (tmp_path / "docs" / "other.md").write_text("# Other\n\n## A section\n")
    (tmp_path / "docs" / "img.png").write_bytes(b"")
    page = tmp_path / "docs" / "page.md"
    page.write_text(
        "# Page\n\n"
        "[fine](other.md) [fine](other.md#a-section) ![fine](img.png) [here](#page)\n"
        "[web](https://example.org/x.md) [mail](mailto:someone@example.org)\n"
        "`[in code](missing-in-code.md)`\n"
        "```\n[in a block](missing-in-block.md)\n```\n"
        "[gone](missing.md) ![gone](missing.png) [no heading](other.md#nowhere)\n"
        "[no local heading](#nowhere) [outside](../../elsewhere.md)\n"
    )
    problems = broken_links(page, root=tmp_path)
    assert [p.split(": ", 1)[1] for p in problems] == [
        "missing.md: no such file",
        "missing.png: no such file",
        "other.md#nowhere: no heading #nowhere in docs/other.md",
        "#nowhere: no heading #nowhere in docs/page.md",
        "../../elsewhere.md: outside the repository",
    ]


def test_the_path_checker_finds_what_is_forbidden(tmp_path):
    ok, bad, worse = tmp_path / "ok.md", tmp_path / "bad.py", tmp_path / "worse.md"
    ok.write_text("see docs/model.md\n")
    bad.write_text("# the spec, " + FORBIDDEN[1] + "\n")
    worse.write_text("in " + FORBIDDEN[0] + "/reference\n")
    assert files_mentioning([ok, bad, worse]) == [f"{bad}: {FORBIDDEN[1]}", f"{worse}: {FORBIDDEN[0]}"]

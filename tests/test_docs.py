"""README.md and docs/ say what the repository holds and runs.

- Every relative link and image in README.md and docs/*.md resolves to a file or folder here, and
  every `#anchor` into a markdown page to one of its headings.
- Every repository path written in code (inline backticks or a fenced block) that starts with one of
  the repository's top-level folders (`results/`, `lerobot_korr/`, `configs/`, ...) exists; `<name>`
  placeholders, `*` globs and `{a,b}` alternatives must match at least one path.
- The README's two set-up commands (the block after its `<!-- setup-commands -->` marker) are the ones
  scripts/setup.sh and .ci/run run, and the README fits in 12,000 bytes.

Keeping the pages true is part of every change, not only of this test: a change in behaviour (a flag,
a default, an output, a number) updates the docs page that describes it in the same change, and every
number in README.md and docs/ names the results/ file (or run folder) that records it. See
CONTRIBUTING.md.
"""

from __future__ import annotations

import itertools
import re
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
README_MAX_BYTES = 12_000
SETUP_MARKER = "<!-- setup-commands -->"
# Top-level folders whose paths, written in code, are checked to exist.
REPO_DIRS = (
    ".ci",
    "benchmarks",
    "configs",
    "docs",
    "experiments",
    "lerobot_korr",
    "policies",
    "results",
    "runs",
    "scripts",
    "tests",
)

FENCE_RE = re.compile(r"^(```|~~~)[^\n]*\n(.*?)^\1[ \t]*$", re.M | re.S)
INLINE_CODE_RE = re.compile(r"(`+)(.+?)\1", re.S)
# [text](target) and ![alt](target), with an optional "title".
LINK_RE = re.compile(r"!?\[(?:[^\[\]]|\[[^\]]*\])*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
# A path: a top-level folder, then anything up to a space, quote, bracket or separator, with `{a,b}`
# alternatives allowed.
PATH_RE = re.compile(
    r"(?<![\w./\-<>])((?:"
    + "|".join(re.escape(d) for d in REPO_DIRS)
    + r")/(?:[^\s`'\"(),;|{}]|\{[^{}\s]*\})*)"
)
# Names that look like repository paths and are not: the env's gymnasium id.
NOT_PATHS = {"lerobot_korr/Furniture-v0"}
GLOB_CHARS = set("*?[")


def doc_files(root: Path = REPO) -> list[Path]:
    """README.md and every page under docs/."""
    return [root / "README.md", *sorted((root / "docs").glob("**/*.md"))]


def split_code(text: str) -> tuple[str, list[str]]:
    """The text with fenced blocks and inline code blanked out, and the code itself (blocks, spans)."""
    code: list[str] = []

    def keep(group: int):
        def blank(match: re.Match[str]) -> str:
            code.append(match.group(group))
            return re.sub(r"[^\n]", " ", match.group(0))

        return blank

    prose = INLINE_CODE_RE.sub(keep(2), FENCE_RE.sub(keep(2), text))
    return prose, code


def link_targets(text: str) -> list[str]:
    """Targets of the markdown links and images in the prose (not in code)."""
    prose, _ = split_code(text)
    return [m.group(1) for m in LINK_RE.finditer(prose)]


def is_external(target: str) -> bool:
    return bool(re.match(r"^[a-zA-Z][a-zA-Z0-9+.-]*:", target)) or target.startswith("//")


def heading_anchors(text: str) -> set[str]:
    """The anchors GitHub gives a page's headings: lower case, punctuation dropped, spaces to hyphens,
    repeats numbered."""
    prose = FENCE_RE.sub(lambda m: re.sub(r"[^\n]", " ", m.group(0)), text).replace("`", "")
    anchors: set[str] = set()
    for match in re.finditer(r"^#{1,6}[ \t]+(.+?)[ \t#]*$", prose, re.M):
        slug = re.sub(r"[^\w\- ]", "", match.group(1).strip().lower()).replace(" ", "-")
        candidate, n = slug, 0
        while candidate in anchors:
            n += 1
            candidate = f"{slug}-{n}"
        anchors.add(candidate)
    return anchors


def broken_links(md_file: Path) -> list[str]:
    """Relative link targets of `md_file` that point at nothing: a missing file, or an anchor that no
    heading of the markdown page it names has."""
    broken = []
    for target in link_targets(md_file.read_text(encoding="utf-8")):
        if is_external(target):
            continue
        path, _, anchor = target.partition("#")
        path = path.split("?", 1)[0]
        dest = md_file.parent / path if path else md_file
        if not dest.exists():
            broken.append(target)
        elif anchor and dest.suffix == ".md" and anchor not in heading_anchors(dest.read_text("utf-8")):
            broken.append(target)
    return broken


def expand_braces(pattern: str) -> list[str]:
    """`configs/policy/{korr,resip}.yaml` -> both paths (one level of braces, any number of groups)."""
    parts = re.split(r"\{([^{}]*,[^{}]*)\}", pattern)
    choices = [[p] if i % 2 == 0 else p.split(",") for i, p in enumerate(parts)]
    return ["".join(c) for c in itertools.product(*choices)]


def repo_paths(text: str) -> list[str]:
    """Paths under the repository's top-level folders written in code (inline or fenced)."""
    _, code = split_code(text)
    paths = []
    for chunk in code:
        for match in PATH_RE.finditer(chunk):
            path = match.group(1).rstrip(".:")
            # A path that runs into a shell variable or a command substitution is not checkable.
            if "$" in path or path in NOT_PATHS:
                continue
            paths.append(path)
    return paths


def path_exists(path: str, root: Path = REPO) -> bool:
    for candidate in expand_braces(re.sub(r"<[^<>]*>", "*", path)):
        candidate = candidate.rstrip("/") or candidate
        if GLOB_CHARS & set(candidate):
            if next(root.glob(candidate), None) is not None:
                return True
        elif (root / candidate).exists():
            return True
    return False


def missing_paths(md_file: Path, root: Path = REPO) -> list[str]:
    """Repository paths written in `md_file`'s code that do not exist under `root`."""
    return [p for p in repo_paths(md_file.read_text(encoding="utf-8")) if not path_exists(p, root)]


def check_docs(root: Path = REPO) -> list[str]:
    """Every problem in README.md and docs/*.md, one line each (empty when all is well)."""
    problems = []
    for md_file in doc_files(root):
        if not md_file.is_file():
            problems.append(f"{md_file.relative_to(root)}: missing")
            continue
        name = md_file.relative_to(root)
        problems += [f"{name}: broken link {target}" for target in broken_links(md_file)]
        problems += [f"{name}: no such path {path}" for path in missing_paths(md_file, root)]
    return problems


def command_lines(script: str) -> list[str]:
    """The script's commands, one per line, without comments and blank lines."""
    lines = []
    for line in script.splitlines():
        line = line.split(" #", 1)[0].strip() if not line.lstrip().startswith("#") else ""
        if line:
            lines.append(line)
    return lines


def readme_setup_commands(readme: str) -> list[str]:
    """The commands of the first fenced block after the set-up marker."""
    assert SETUP_MARKER in readme, f"README.md has no {SETUP_MARKER} marker before its set-up block"
    after = readme.split(SETUP_MARKER, 1)[1]
    block = FENCE_RE.search(after)
    assert block is not None, f"no fenced code block after {SETUP_MARKER}"
    return command_lines(block.group(2))


# ---------------------------------------------------------------------------------------------------------


def test_links_and_paths_in_readme_and_docs_exist():
    problems = check_docs()
    assert not problems, "README.md / docs/ point at what is not there:\n" + "\n".join(problems)


def test_docs_folder_holds_the_pages():
    pages = {p.name for p in (REPO / "docs").glob("*.md")}
    expected = {
        "world.md",
        "base_policy.md",
        "korr_policy.md",
        "refinement.md",
        "results.md",
        "speed.md",
        "development.md",
    }
    assert expected <= pages, f"docs/ lacks {sorted(expected - pages)}"
    readme_links = set(link_targets((REPO / "README.md").read_text(encoding="utf-8")))
    assert {f"docs/{p}" for p in expected} <= readme_links, "the README links every docs page"


def test_readme_fits():
    size = len((REPO / "README.md").read_bytes())
    assert size <= README_MAX_BYTES, f"README.md is {size} bytes, more than {README_MAX_BYTES}"


def test_readme_setup_commands_are_what_setup_and_ci_run():
    readme = (REPO / "README.md").read_text(encoding="utf-8")
    setup_cmd, test_cmd = readme_setup_commands(readme)
    setup = command_lines((REPO / "scripts" / "setup.sh").read_text())
    ci = command_lines((REPO / ".ci" / "run").read_text())

    # The first command is the set-up script, which CI runs too (install only) ...
    assert setup_cmd == "bash scripts/setup.sh"
    assert any(line.endswith(setup_cmd) for line in ci), f".ci/run does not run {setup_cmd!r}"
    # ... and which runs the main job the README describes.
    assert ".venv/bin/lerobot-korr-quickstart" in setup, "scripts/setup.sh no longer runs the quickstart"
    assert "lerobot-korr-quickstart" in readme
    # The second is the test command, exactly as CI runs it, with the interpreter setup.sh installs into.
    assert test_cmd in ci, f".ci/run does not run the README's test command {test_cmd!r}"
    assert test_cmd.startswith(".venv/bin/python ")
    assert any(".venv/bin/python -m pip install" in line and ".[test]" in line for line in setup)


# ---------------------------------------------------------------------------------------------------------
# The checker itself finds what is broken.


def test_checker_reports_broken_links_and_paths(tmp_path):
    (tmp_path / "docs").mkdir()
    (tmp_path / "results").mkdir()
    (tmp_path / "results" / "table.md").write_text("x")
    (tmp_path / "docs" / "world.png").write_bytes(b"")
    (tmp_path / "docs" / "page.md").write_text(
        "# Page\n\n## The `korr` policy: saves\n\n"
        "[back](../README.md#set-up) [gone](missing.md) [web](https://example.com/x.md)\n"
        "![picture](world.png) ![lost](lost.png) [here](#page) [mail](mailto:a@b.c)\n"
        "[section](#the-korr-policy-saves) [no section](#nowhere) [readme](../README.md#absent)\n\n"
        "Recorded in `results/table.md` and `results/nowhere.txt`; `outputs/not_checked.json`.\n\n"
        "```bash\nrun --config_path=configs/none.yaml --out=results/<name>.md\n```\n"
    )
    (tmp_path / "README.md").write_text(
        "# x\n\n## Set up\n\nSee [the page](docs/page.md#page) and [that](docs/absent.md).\n"
    )

    assert sorted(check_docs(tmp_path)) == [
        "README.md: broken link docs/absent.md",
        "docs/page.md: broken link #nowhere",
        "docs/page.md: broken link ../README.md#absent",
        "docs/page.md: broken link lost.png",
        "docs/page.md: broken link missing.md",
        "docs/page.md: no such path configs/none.yaml",
        "docs/page.md: no such path results/nowhere.txt",
    ]


def test_checker_expands_placeholders_globs_and_braces(tmp_path):
    for name in ("korr.yaml", "resip.yaml"):
        (tmp_path / "configs" / "policy").mkdir(parents=True, exist_ok=True)
        (tmp_path / "configs" / "policy" / name).write_text("")
    assert path_exists("configs/policy/{korr,resip}.yaml", tmp_path)
    assert path_exists("configs/policy/<name>.yaml", tmp_path)
    assert path_exists("configs/policy/*.yaml", tmp_path)
    assert path_exists("configs/policy/", tmp_path)
    assert not path_exists("configs/train/<name>.yaml", tmp_path)
    assert not path_exists("configs/policy/{korr,mlp}_x.yaml", tmp_path)


def test_setup_block_is_parsed(tmp_path):
    readme = (
        f"# x\n\n{SETUP_MARKER}\n```bash\nbash scripts/setup.sh   # installs\n"
        ".venv/bin/python -m pytest  # tests\n```\n\n```bash\nother\n```\n"
    )
    assert readme_setup_commands(readme) == ["bash scripts/setup.sh", ".venv/bin/python -m pytest"]

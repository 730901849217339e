"""Every ```python block of README.md and of the docs pages runs, so the snippets cannot go stale.

Per page, the blocks run in order in one namespace, in a temporary working directory. A
block whose previous non-blank line is ``<!-- slow -->`` takes more than a few seconds: it
runs only under the ``slow`` marker (``make test-all``), where the page's blocks all run in
order; by default the others run, in order, without it (so a fast block must not need a
slow one). A ```text block whose previous non-blank line is ``<!-- output -->`` is what the
python block just before it prints: the printed text must be exactly that.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import re
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SKIPPED_DIRS = {"_build", "_generated"}

_FENCE = re.compile(r"^(?P<indent>[ \t]*)(?P<fence>`{3,}|~{3,})[ \t]*(?P<info>[^`\s]*)(?P<rest>.*)$")
_MARKER = re.compile(r"^\s*<!--\s*(?P<name>slow|output)\s*-->\s*$")


@dataclass
class Block:
    """A ```python block of a page: where it starts, its code, whether it is slow, and what it prints."""

    page: Path
    line: int
    code: str
    slow: bool = False
    output: str | None = None

    def __str__(self) -> str:
        return f"{self.page.relative_to(ROOT)}:{self.line}"


def fenced_blocks(text: str) -> list[tuple[int, str, str, str | None]]:
    """The fenced blocks of a Markdown text: ``(line of the opening fence, info, content,
    marker)``, the marker being the HTML comment on the previous non-blank line, if any."""
    lines = text.splitlines()
    blocks = []
    i = 0
    while i < len(lines):
        match = _FENCE.match(lines[i])
        if match is None or (match["fence"][0] == "`" and "`" in match["rest"]):  # `` ```x``` `` is inline code
            i += 1
            continue
        indent, fence, info = len(match["indent"]), match["fence"], match["info"]
        previous = next((line for line in reversed(lines[:i]) if line.strip()), "")
        marker = _MARKER.match(previous)
        body, j = [], i + 1
        while j < len(lines) and not (lines[j].strip().startswith(fence[0] * len(fence)) and lines[j].strip().strip(fence[0]) == ""):
            body.append(lines[j][indent:] if lines[j][:indent].strip() == "" else lines[j])
            j += 1
        blocks.append((i + 1, info, "\n".join(body) + "\n", marker["name"] if marker else None))
        i = j + 1
    return blocks


def python_blocks(page: Path) -> list[Block]:
    """The page's ```python blocks, each with its expected output if the page shows one."""
    result: list[Block] = []
    previous_python = False
    for line, info, content, marker in fenced_blocks(page.read_text()):
        if info == "python":
            result.append(Block(page, line, content, slow=marker == "slow"))
            previous_python = True
            continue
        if marker == "output":
            if not previous_python or result[-1].output is not None:
                raise AssertionError(f"{page.relative_to(ROOT)}:{line}: an <!-- output --> block must follow a python block")
            result[-1].output = content
        previous_python = False
    return result


def pages() -> list[Path]:
    docs = sorted(p for p in (ROOT / "docs").rglob("*.md") if not SKIPPED_DIRS & set(p.relative_to(ROOT / "docs").parts))
    return [ROOT / "README.md", *docs]


def _cases() -> list:
    cases = []
    for page in pages():
        blocks = python_blocks(page)
        name = str(page.relative_to(ROOT))
        if any(not b.slow for b in blocks):
            cases.append(pytest.param(page, False, id=name))
        if any(b.slow for b in blocks):
            cases.append(pytest.param(page, True, id=f"{name}[slow]", marks=pytest.mark.slow))
    return cases


@pytest.mark.parametrize(("page", "with_slow"), _cases())
def test_page_snippets_run(page: Path, with_slow: bool, tmp_path, monkeypatch) -> None:
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("MPLBACKEND", "Agg")
    namespace: dict = {"__name__": "__docs__"}
    for block in python_blocks(page):
        if block.slow and not with_slow:
            continue
        printed = io.StringIO()
        with contextlib.redirect_stdout(printed):
            try:
                exec(compile(block.code, str(block), "exec"), namespace)  # noqa: S102 (the docs' own code)
            except Exception as error:
                raise AssertionError(f"the snippet at {block} raised {type(error).__name__}: {error}") from error
        if block.output is not None:
            assert printed.getvalue() == block.output, f"the snippet at {block} printed another output than the page shows"


def test_markers_are_parsed() -> None:
    """The conventions above, on a small page: slow blocks, shown outputs, fences of four backticks."""
    page = """text
```python
a = 1
```
<!-- output -->
```text

```

<!-- slow -->

```python
b = a
```
````md
```python
not code
```
````
  ```python
  c = 2
  ```
```` ```python ```` at the start of a line is inline code, not a fence.
"""
    blocks = fenced_blocks(page)
    assert [(info, marker) for _, info, _, marker in blocks] == [
        ("python", None), ("text", "output"), ("python", "slow"), ("md", None), ("python", None),
    ]
    assert blocks[4][2] == "c = 2\n"


def test_every_page_is_found() -> None:
    names = {str(p.relative_to(ROOT)) for p in pages()}
    assert {"README.md", "docs/algorithm.md", "docs/training.md", "docs/environments/index.md"} <= names
    assert not any("_build" in n or "_generated" in n for n in names)


# -- docs/algorithm.md's table of the paper's algorithm lines against the code ---------------------

ALGORITHM_TABLE = "### Algorithm lines in the code"
BOX_LINES = {"1": 30, "2": 19, "3": 19}  # the lines of Algorithms 1, 2 and 3 in the paper's boxes
CODE_DIRS = ("sb3_csrl", "envs")
_CITE = re.compile(r"^`(?P<file>[\w/]+\.py):(?P<line>\d+)` `(?P<anchor>[^`]+)`$")
_IDENTIFIER = re.compile(r"^[A-Za-z_]\w*$")
_NAMED_LINES = re.compile(r"\blines? (\d+(?:\s*(?:-|,|and)\s*\d+)*)", re.IGNORECASE)


@dataclass
class LineRow:
    """One row of the table: the box's lines it covers and the cited ``file:LINE`` with its anchor."""

    number: int  # the row's place in the table, from 1
    algorithm: str
    lines: set[int]
    what: str
    file: str | None = None
    line: int = 0
    anchor: str = ""

    def __str__(self) -> str:
        return f"row {self.number} (Algorithm {self.algorithm}, line(s) {sorted(self.lines)}: {self.what!r})"


def line_numbers(text: str) -> set[int]:
    """``"3-5, 8-9"`` -> {3, 4, 5, 8, 9}; ``"12 and 14"`` -> {12, 14}."""
    numbers: set[int] = set()
    for part in re.split(r",|\band\b", text):
        low, _, high = part.strip().partition("-")
        numbers.update(range(int(low), int(high or low) + 1))
    return numbers


def algorithm_rows(page: Path = ROOT / "docs" / "algorithm.md") -> list[LineRow]:
    """The rows of the page's table of algorithm lines (the first table after its heading)."""
    lines = page.read_text().splitlines()
    start = lines.index(ALGORITHM_TABLE)
    table = []
    for line in lines[start + 1 :]:
        if line.startswith("#"):
            break
        if line.startswith("|"):
            table.append(line)
        elif table:
            break
    rows = []
    for number, line in enumerate(table[2:], 1):  # after the header and its rule
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        assert len(cells) == 4, f"docs/algorithm.md, table row {number} has {len(cells)} cells, not 4: {line}"
        algorithm, covered, what, code = cells
        row = LineRow(number, algorithm, line_numbers(covered), what)
        if code != "none":
            cite = _CITE.match(code)
            assert cite, f"{row}: the code cell {code!r} is not `file.py:LINE` `anchor` (or none)"
            row.file, row.line, row.anchor = cite["file"], int(cite["line"]), cite["anchor"]
        rows.append(row)
    return rows


def code_file(name: str) -> Path:
    """The cited file: a path from the repository's root, else a module of sb3_csrl/ or envs/."""
    if "/" in name:
        return ROOT / name
    found = [ROOT / d / name for d in CODE_DIRS if (ROOT / d / name).is_file()]
    assert len(found) <= 1, f"{name} is in both {CODE_DIRS}: cite it with its folder"
    return found[0] if found else ROOT / CODE_DIRS[0] / name


def anchor_matches(anchor: str, text: str) -> bool:
    """A name is matched by its ``def`` or ``class`` line, any other anchor by a line containing it."""
    if _IDENTIFIER.match(anchor):
        return re.match(rf"\s*(?:async\s+)?(?:def|class)\s+{re.escape(anchor)}\b", text) is not None
    return anchor in text


def row_problems(row: LineRow) -> list[str]:
    """What is wrong with one row's citation (empty: nothing), each saying where the anchor is now."""
    if row.file is None:
        return []
    path = code_file(row.file)
    if not path.is_file():
        return [f"{row}: {row.file} is not a file under {' or '.join(CODE_DIRS)}/"]
    lines = path.read_text().splitlines()
    problems = []
    text = lines[row.line - 1] if 1 <= row.line <= len(lines) else ""
    if not anchor_matches(row.anchor, text):
        now = [i for i, line in enumerate(lines, 1) if anchor_matches(row.anchor, line)]
        where = f"it is now at line(s) {now} of {row.file}" if now else f"it is nowhere in {row.file}"
        kind = "the def or class of" if _IDENTIFIER.match(row.anchor) else "a line containing"
        problems.append(f"{row}: `{row.file}:{row.line}` should be {kind} `{row.anchor}` but reads {text.strip()!r}; {where}")
    named = set().union(*(line_numbers(m) for m in _NAMED_LINES.findall(row.anchor)))
    if named and not named & row.lines:
        problems.append(f"{row}: its anchor `{row.anchor}` names line(s) {sorted(named)}, none of the row's")
    return problems


def test_algorithm_line_table() -> None:
    """Every ``file:LINE`` of docs/algorithm.md's table of algorithm lines is a file under
    sb3_csrl/ (or envs/) whose cited line holds the row's anchor (a name's def, or the text), an
    anchor naming lines of the box names the row's, and every line of each box has a row."""
    rows = algorithm_rows()
    assert rows, f"docs/algorithm.md has no table under {ALGORITHM_TABLE!r}"
    problems = [problem for row in rows for problem in row_problems(row)]
    for algorithm, n_lines in BOX_LINES.items():
        covered = set().union(*(row.lines for row in rows if row.algorithm == algorithm))
        if covered != set(range(1, n_lines + 1)):
            missing, extra = sorted(set(range(1, n_lines + 1)) - covered), sorted(covered - set(range(1, n_lines + 1)))
            problems.append(f"Algorithm {algorithm} has {n_lines} lines: no row covers {missing}" + (f", rows cite lines {extra} it has not" if extra else ""))
    assert {row.algorithm for row in rows} <= set(BOX_LINES), f"the table names algorithms beyond {sorted(BOX_LINES)}"
    assert not problems, "docs/algorithm.md's table of algorithm lines disagrees with the code:\n" + "\n".join(problems)


def test_algorithm_line_check_fails_on_a_moved_line() -> None:
    """The check above is able to fail: a row cited one line off, or naming another line, is
    reported with the line where its anchor is."""
    row = next(r for r in algorithm_rows() if r.anchor == "construct_smdp")
    moved = dataclasses.replace(row, line=row.line + 1)
    (problem,) = row_problems(moved)
    assert f"it is now at line(s) [{row.line}] of smdp.py" in problem and f"row {row.number} " in problem
    wrong = dataclasses.replace(row, file="smdp.py", line=row.line, anchor="# line 1", lines={3})
    assert any("names line(s) [1], none of the row's" in p for p in row_problems(wrong))
    assert row_problems(dataclasses.replace(row, file="no_such_module.py"))[0].endswith("is not a file under sb3_csrl or envs/")

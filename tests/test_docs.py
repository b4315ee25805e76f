"""The documentation lives in the repository and is true of the code: every relative link of README.md and
docs/*.md resolves (file and heading), every section of docs/design.md that the code cites exists, no file refers
to a folder outside the repository or to the design file's old name, every dotted name the documentation gives
(``physics.advance``, ``data.plausibility``) and every source file it names exists, and every ``editfollower``
command line in its code blocks parses with the real argument parser (so a renamed or missing flag fails here).
Each checker is also run on a planted mistake, so each can fail."""

from __future__ import annotations

import importlib
import pkgutil
import re
import shlex
from collections.abc import Iterable, Iterator
from pathlib import Path
from types import ModuleType

import editfollower
from editfollower.cli import build_parser

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
DESIGN = DOCS / "design.md"
#: What is searched for references: the repository's own text, not build outputs, caches or the environment.
SCANNED = ("src", "tests", "benchmarks", "scripts", "docs", ".ci", "README.md", "pyproject.toml")
SKIPPED_DIRS = frozenset({"__pycache__", ".pytest_cache", ".ruff_cache", ".hypothesis"})
SKIPPED_SUFFIXES = (".egg-info",)  # pip's build metadata copies README.md; it is not part of the repository
#: Places outside the repository (split so that this file does not spell them out).
OUTSIDE = (
    re.compile(re.escape("../" + "shared")),
    re.compile(re.escape("/work/" + "shared")),
    re.compile("shared" + r"\s+folder", re.IGNORECASE),
)
#: The founding design file's name (uppercase): the design is docs/design.md now.
OLD_DESIGN = re.compile(r"\bDESIGN" + r"\.md\b")
FENCE = re.compile(r"^(```|~~~).*?^\1", re.MULTILINE | re.DOTALL)
CODE_SPAN = re.compile(r"`[^`\n]*`")
INLINE_LINK = re.compile(r"!?\[[^\]\n]*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
REFERENCE_LINK = re.compile(r"^\s{0,3}\[[^\]\n]+\]:\s*<?(\S+?)>?(?:\s+\"[^\"]*\")?\s*$", re.MULTILINE)
HEADING = re.compile(r"^#{1,6}[ \t]+(.+?)[ \t]*#*[ \t]*$", re.MULTILINE)
SCHEME = re.compile(r"^[A-Za-z][A-Za-z0-9+.-]*:")
#: A citation of docs/design.md as docstrings write it: the file, then quoted section names, separated by commas
#: or in parentheses (they may continue on the next line).
CITATION = re.compile(r"docs/design\.md\"?((?:\s*[,;:(]?\s*\"[^\"\n]+\")+)")


#: A dotted name in a code span, optionally called (``physics.advance(gap, ...)``); file names are left to FILE_NAME.
DOTTED_NAME = re.compile(r"`([A-Za-z_]\w*(?:\.\w+)+)(?:\([^`]*\))?`")
#: A source file in a code span: a path from the repository root or from the package (``fastpath/lstm.py``).
FILE_NAME = re.compile(r"`([\w./-]+\.py)`")
FILE_SUFFIXES = (".py", ".csv", ".txt", ".png", ".svg", ".md", ".json", ".parquet", ".pt", ".onnx", ".tex", ".html")
#: A command line of the CLI in a code block: ``editfollower VERB ...``, ``.venv/bin/editfollower ...`` or
#: ``python -m editfollower.cli ...`` (as torchrun runs it); what follows `` #`` is a comment.
COMMAND = re.compile(r"(?:^|\s)(?:\S*/)?(?:editfollower|-m editfollower\.cli)\s+(\S.*)$")
#: A fenced shell code block (``bash``, ``sh``, ``shell``, ``console``); diagrams and Python are not commands.
SHELL_BLOCK = re.compile(r"^```(?:bash|sh|shell|console)[ \t]*\n(.*?)^```", re.MULTILINE | re.DOTALL)


def markdown_files() -> list[Path]:
    """README.md and every Markdown file under docs/."""
    return [ROOT / "README.md", *sorted(DOCS.rglob("*.md"))]


def prose(text: str) -> str:
    """Markdown text without fenced code blocks and code spans, where nothing is a link or a heading."""
    return CODE_SPAN.sub("", FENCE.sub("", text))


def heading_anchors(text: str) -> set[str]:
    """GitHub's anchors of a Markdown file's headings: lower case, punctuation dropped, spaces as hyphens, a
    repeated heading numbered ``-1``, ``-2``..."""
    anchors: set[str] = set()
    seen: dict[str, int] = {}
    for title in HEADING.findall(FENCE.sub("", text)):
        slug = re.sub(r"[^\w\- ]", "", title.strip().lower()).replace(" ", "-")
        count = seen.get(slug, 0)
        seen[slug] = count + 1
        anchors.add(slug if count == 0 else f"{slug}-{count}")
    return anchors


def heading_titles(text: str) -> set[str]:
    """The headings of a Markdown file as written."""
    return {title.strip() for title in HEADING.findall(FENCE.sub("", text))}


def broken_links(path: Path, root: Path) -> list[str]:
    """Every relative link of the Markdown file ``path`` that leaves ``root``, names no file there, or names a
    heading its Markdown target does not have; external links (``https:``, ``mailto:``) are not followed."""
    text = path.read_text(encoding="utf-8")
    body = prose(text)
    problems = []
    for target in INLINE_LINK.findall(body) + REFERENCE_LINK.findall(body):
        if SCHEME.match(target):
            continue
        file_part, _, anchor = target.partition("#")
        resolved = (path.parent / file_part).resolve() if file_part else path.resolve()
        if not resolved.is_relative_to(root.resolve()):
            problems.append(f"{path.name}: {target} points outside the repository")
        elif not resolved.exists():
            problems.append(f"{path.name}: {target} does not exist")
        elif (
            anchor
            and resolved.suffix == ".md"
            and anchor.lower() not in heading_anchors(resolved.read_text(encoding="utf-8"))
        ):
            problems.append(f"{path.name}: {target} names no heading of {resolved.name}")
    return problems


def text_files(root: Path, names: tuple[str, ...] = SCANNED) -> Iterator[tuple[str, str]]:
    """(path relative to ``root``, text) of the UTF-8 text files under ``names`` (files or folders relative to
    ``root``), without caches and build metadata; binary files are left out."""
    for name in names:
        top = root / name
        candidates = [top] if top.is_file() else sorted(top.rglob("*")) if top.is_dir() else []
        for path in candidates:
            parts = path.relative_to(root).parts
            if not path.is_file() or any(p in SKIPPED_DIRS or p.endswith(SKIPPED_SUFFIXES) for p in parts):
                continue
            try:
                yield path.relative_to(root).as_posix(), path.read_text(encoding="utf-8")
            except UnicodeDecodeError:
                continue


def matches(files: Iterable[tuple[str, str]], patterns: tuple[re.Pattern[str], ...]) -> list[str]:
    """``file:line: text`` of every line of ``files`` ((name, text) pairs) that one of ``patterns`` matches."""
    found = []
    for name, text in files:
        for number, line in enumerate(text.splitlines(), start=1):
            if any(p.search(line) for p in patterns):
                found.append(f"{name}:{number}: {line.strip()}")
    return found


def unknown_citations(files: Iterable[tuple[str, str]], titles: set[str]) -> list[str]:
    """``file: "Section"`` for every quoted section name that a citation of docs/design.md in ``files`` ((name,
    text) pairs) gives and ``titles`` lacks."""
    missing = []
    for name, text in files:
        for group in CITATION.findall(text):
            for section in re.findall(r"\"([^\"\n]+)\"", group):
                if section not in titles:
                    missing.append(f'{name}: "{section}"')
    return missing


def package_modules() -> dict[str, str]:
    """The names a doc may start a dotted name with -> the module they name, relative to editfollower: every
    top-level module and package (``data``, ``config``), and the last part of every submodule whose last part is
    unique in the package (``physics`` -> ``core.physics``, ``sim`` -> ``control.sim``)."""
    found = [
        m.name.removeprefix("editfollower.") for m in pkgutil.walk_packages(editfollower.__path__, "editfollower.")
    ]
    short: dict[str, list[str]] = {}
    for name in found:
        short.setdefault(name.rpartition(".")[2], []).append(name)
    names = {leaf: full[0] for leaf, full in short.items() if len(full) == 1}
    return {**names, **{name: name for name in found if "." not in name}}


def _import(name: str) -> ModuleType | None:
    """``editfollower.<name>`` imported, or None when no such module exists; a module whose optional dependency
    is missing raises ``ModuleNotFoundError`` naming that dependency, which the caller treats as unknowable."""
    try:
        return importlib.import_module(f"editfollower.{name}")
    except ModuleNotFoundError as error:
        if error.name is not None and (error.name == "editfollower" or error.name.startswith("editfollower.")):
            return None
        raise


def name_exists(name: str, modules: dict[str, str]) -> bool | None:
    """Whether the dotted ``name`` (``physics.advance``, ``data.store.SKIPPED_COLUMNS``, ``TrainConfig.anchor``
    after a module) is a module of editfollower or an attribute (or dataclass field) of one; None when its first
    part is not an editfollower module (``acc.step``, ``torch.load``) or an optional dependency is missing."""
    parts = name.split(".")
    if parts[0] not in modules:
        return None
    parts = [*modules[parts[0]].split("."), *parts[1:]]
    try:
        for i in range(len(parts), 0, -1):
            obj: object = _import(".".join(parts[:i]))
            if obj is not None:
                break
        else:
            return False
    except ModuleNotFoundError:
        return None
    for attribute in parts[i:]:
        if not hasattr(obj, attribute):
            fields = getattr(obj, "__dataclass_fields__", {}) or getattr(obj, "__annotations__", {})
            return isinstance(obj, type) and attribute in fields  # a field without a class-level default
        obj = getattr(obj, attribute)
    return True


def unknown_names(files: Iterable[tuple[str, str]], modules: dict[str, str]) -> list[str]:
    """``file: name`` for every dotted editfollower name in a code span of ``files`` ((name, text) pairs) that
    does not exist."""
    missing = []
    for file, text in files:
        for name in DOTTED_NAME.findall(text):
            if not name.endswith(FILE_SUFFIXES) and name_exists(name, modules) is False:
                missing.append(f"{file}: {name}")
    return missing


def missing_files(files: Iterable[tuple[str, str]], root: Path) -> list[str]:
    """``file: path`` for every ``.py`` path in a code span of ``files`` that exists neither from ``root`` nor
    from the package folder ``root/src/editfollower`` or one of its subpackages (``physics.py`` is
    ``core/physics.py``; templates such as ``data/<source>.py`` are skipped)."""
    package = root / "src" / "editfollower"
    bases = [root, package, *(init.parent for init in package.rglob("__init__.py"))]
    missing = []
    for file, text in files:
        for path in FILE_NAME.findall(text):
            if not any((base / path).is_file() for base in bases):
                missing.append(f"{file}: {path}")
    return missing


def command_lines(text: str) -> list[list[str]]:
    """The arguments after ``editfollower`` of every CLI command line in the fenced shell code blocks of ``text``
    (one per ``&&``-separated part of a line, comments dropped)."""
    commands = []
    for block in SHELL_BLOCK.findall(text):
        for line in block.splitlines():
            for part in line.split(" #")[0].split("&&"):
                match = COMMAND.search(part.strip())
                if match:
                    commands.append(shlex.split(match.group(1)))
    return commands


def unparsable_commands(files: Iterable[tuple[str, str]]) -> list[str]:
    """``file: editfollower ARGS`` for every command line of ``files`` that the CLI's parser refuses."""
    bad = []
    for file, text in files:
        for argv in command_lines(text):
            try:
                build_parser().parse_args(argv)
            except SystemExit:
                bad.append(f"{file}: editfollower {shlex.join(argv)}")
    return bad


def documentation() -> list[tuple[str, str]]:
    """(name, text) of README.md and every Markdown file under docs/."""
    return [(p.relative_to(ROOT).as_posix(), p.read_text(encoding="utf-8")) for p in markdown_files()]


def test_docs_exist_and_readme_links_them() -> None:
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    for name in ("design.md", "departures.md", "architecture.md", "results.md"):
        assert (DOCS / name).is_file(), name
        assert f"(docs/{name}" in readme, f"README.md does not link docs/{name}"


def test_relative_links_resolve() -> None:
    problems = [problem for path in markdown_files() for problem in broken_links(path, ROOT)]
    assert not problems, "\n".join(problems)


def test_design_sections_that_the_code_cites_exist() -> None:
    titles = heading_titles(DESIGN.read_text(encoding="utf-8"))
    missing = unknown_citations(text_files(ROOT, ("src", "tests", "benchmarks", "scripts")), titles)
    assert not missing, "docs/design.md has no such section:\n" + "\n".join(missing)


def test_no_reference_outside_the_repository() -> None:
    found = matches(text_files(ROOT), OUTSIDE)
    assert not found, "\n".join(found)


def test_no_reference_to_the_old_design_file() -> None:
    found = matches(text_files(ROOT), (OLD_DESIGN,))
    assert not found, "cite docs/design.md instead:\n" + "\n".join(found)


def test_names_the_docs_give_exist() -> None:
    missing = unknown_names(documentation(), package_modules())
    assert not missing, "no such name in editfollower:\n" + "\n".join(missing)


def test_files_the_docs_name_exist() -> None:
    missing = missing_files(documentation(), ROOT)
    assert not missing, "no such file:\n" + "\n".join(missing)


def test_command_lines_in_the_docs_parse() -> None:
    commands = [argv for _, text in documentation() for argv in command_lines(text)]
    assert ["pipeline", "--out", "runs/fhwa"] in commands  # the README's main command is among those checked
    bad = unparsable_commands(documentation())
    assert not bad, "the CLI refuses:\n" + "\n".join(bad)


def test_code_checkers_catch_planted_mistakes(capsys) -> None:
    modules = package_modules()
    page = [
        (
            "README.md",
            "`physics.advance(gap, v_follower)` `data.plausibility.SPEED_RANGE` `train.TrainConfig.anchor` "
            "`physics.no_such_step` `definitions.py` `acc.step` `physics.py` `fastpath/lstm.py` `tests/nothing.py`\n"
            "```bash\nbash scripts/setup.sh && .venv/bin/editfollower pipeline --out runs/fhwa  # main job\n"
            "editfollower train bundled --model lstm --courtesy none --out r --no-such-flag\n```\n"
            "```\neditfollower <verb>   a diagram, not a command\n```\n",
        )
    ]
    assert unknown_names(page, modules) == ["README.md: physics.no_such_step"]
    assert missing_files(page, ROOT) == ["README.md: tests/nothing.py"]
    assert command_lines(page[0][1])[0] == ["pipeline", "--out", "runs/fhwa"]
    assert unparsable_commands(page) == [
        "README.md: editfollower train bundled --model lstm --courtesy none --out r --no-such-flag"
    ]
    capsys.readouterr()  # argparse's usage message for the refused line


def test_checkers_catch_planted_mistakes(tmp_path: Path) -> None:
    (tmp_path / "docs").mkdir()
    (tmp_path / "docs" / "a.md").write_text("# Title\n\n## Closed loop\n\n## Loss\n", encoding="utf-8")
    page = tmp_path / "README.md"
    page.write_text(
        "[fine](docs/a.md#closed-loop) [gone](docs/b.md) [no heading](docs/a.md#open-loop) [out](../x.md)\n"
        "[web](https://example.org/x) `[code](docs/c.md)`\n\n[ref]: docs/d.md\n",
        encoding="utf-8",
    )
    problems = broken_links(page, tmp_path)
    assert len(problems) == 4, problems
    assert all(any(word in p for p in problems) for word in ("b.md", "open-loop", "../x.md", "d.md"))

    (tmp_path / "src").mkdir()
    (tmp_path / "src" / "m.py").write_text(
        '"""See the project\'s shared' + "  folder, /work/" + "shared/x and ../" + "shared/y; DESIGN" + ".md.\n\n"
        "(docs/design" + '.md, "Closed loop",\n"Open loop"), docs/design' + '.md ("Loss")"""\n',
        encoding="utf-8",
    )
    files = list(text_files(tmp_path, ("src",)))
    assert [name for name, _ in files] == ["src/m.py"]
    assert len(matches(files, OUTSIDE)) == 1  # one line, three references
    assert all(len(matches(files, (pattern,))) == 1 for pattern in OUTSIDE)
    assert len(matches(files, (OLD_DESIGN,))) == 1
    titles = heading_titles((tmp_path / "docs" / "a.md").read_text(encoding="utf-8"))
    assert unknown_citations(files, titles) == ['src/m.py: "Open loop"']


def test_heading_anchors_follow_github() -> None:
    text = "# EditFollower: design\n\n## (a) a psi metric, or add one\n\n## Loss\n\n## Loss\n\n```\n# not one\n```\n"
    assert heading_anchors(text) == {"editfollower-design", "a-a-psi-metric-or-add-one", "loss", "loss-1"}

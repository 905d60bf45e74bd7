"""Every `mmcd-data …` / `mmcd-model …` command the README and the guide it points to
(docs/guide.md) show (in code blocks and in inline code) names a subcommand that exists and only
options of that subcommand, read from the typer apps themselves (`cli.data:app`,
`cli.model:app`), so a renamed or removed option cannot linger in the instructions."""

from __future__ import annotations

import re
import shlex

import pytest
import typer
from support import REPO

from cli.data import app as data_app
from cli.model import app as model_app

ROOT = REPO
README = ROOT / "README.md"
# the README's long sections, moved out of it whole
GUIDE = ROOT / "docs" / "guide.md"
APPS = {"mmcd-data": data_app, "mmcd-model": model_app}
PROGRAM_RE = re.compile(r"(?<![\w./-])(mmcd-data|mmcd-model)(?![\w-])")
FENCE_RE = re.compile(r"^```[^\n]*\n(.*?)^```", re.DOTALL | re.MULTILINE)
# a code span may wrap onto the next line, never across a paragraph
INLINE_RE = re.compile(r"(?<!`)`((?:[^`\n]|\n(?![ \t]*\n))+)`(?!`)")
SHELL_STOP = re.compile(r"\s(?:\||\|\||&&|;|>|>>|2>|<)\s|\s#")
PLACEHOLDERS = {"...", "…"}
ALWAYS = {"--help"}  # click adds it to every command


def commands() -> dict[str, dict[str, set[str]]]:
    """program → subcommand → every option string it accepts (--x, --no-x, -x)."""
    out: dict[str, dict[str, set[str]]] = {}
    for program, app in APPS.items():
        group = typer.main.get_command(app)
        assert hasattr(group, "commands"), f"{program}: not a group of commands"
        out[program] = {
            name: {o for p in cmd.params for o in (*p.opts, *p.secondary_opts)} | ALWAYS
            for name, cmd in group.commands.items()
        }
    return out


def shown_commands(text: str) -> list[tuple[int, str]]:
    """(line, command text from the program name on) for each command shown in `text`: every
    line of a fenced block (backslash continuations joined, shell comments and pipes cut), and
    every inline code span outside the blocks."""
    found: list[tuple[int, str]] = []
    outside = text
    for block in FENCE_RE.finditer(text):
        first = text.count("\n", 0, block.start(1)) + 1
        lines = block.group(1).split("\n")
        i = 0
        while i < len(lines):
            start, line = i, lines[i]
            while line.rstrip().endswith("\\") and i + 1 < len(lines):
                i += 1
                line = line.rstrip()[:-1] + " " + lines[i]
            found += [(first + start, c) for c in _commands_in(line)]
            i += 1
        outside = outside.replace(block.group(0), "\n" * block.group(0).count("\n"), 1)
    for span in INLINE_RE.finditer(outside):
        line = outside.count("\n", 0, span.start()) + 1
        # a table cell escapes its pipes (`all\|NAME`): one value, not a shell pipe
        found += [(line, c) for c in _commands_in(span.group(1).replace("\\|", "¦"))]
    return found


def _commands_in(line: str) -> list[str]:
    out = []
    starts = [m.start() for m in PROGRAM_RE.finditer(line)]
    for start, end in zip(starts, [*starts[1:], len(line)]):
        rest = line[start:end]  # up to the next command (the pipeline diagram has several)
        stop = SHELL_STOP.search(" " + rest)
        out.append(" ".join((rest[: stop.start() - 1] if stop else rest).split()))
    return out


def problems_of(command: str, known: dict[str, dict[str, set[str]]]) -> list[str]:
    try:
        tokens = shlex.split(command.replace("[", " ").replace("]", " "))
    except ValueError:  # an unbalanced quote in prose: take the words as they are
        tokens = command.replace("[", " ").replace("]", " ").split()
    program, args = tokens[0], tokens[1:]
    if not args or args[0] in PLACEHOLDERS:
        return []  # the program alone, or `mmcd-data ...` standing for any of its commands
    sub = args[0]
    if sub.startswith("-"):
        return [f"{program} {sub}: an option before the subcommand"]
    if sub not in known[program]:
        return [f"{program} {sub}: no such subcommand (has {', '.join(sorted(known[program]))})"]
    options = known[program][sub]
    bad = []
    for token in args[1:]:
        if re.match(r"^--?[A-Za-z]", token):
            name = token.split("=", 1)[0]
            if name not in options:
                bad.append(f"{program} {sub}: no option {name}")
    return bad


def test_the_parser_reads_blocks_inline_code_and_table_cells():
    text = (
        "Run `mmcd-data split DATASET --case A\\|B [--solo]` or\n"
        "```bash\n"
        "mmcd-model fit --data d \\\n"
        "    --out r   # --not-an-option\n"
        "MMCD_DEBUG=1 mmcd-data ingest x --out y | tee log\n"
        "```\n"
        "then `mmcd-data ...` and `pip install mmcd-data-extra`, `mmcd-model eval\n"
        "--ckpt c`.\n"
    )
    assert shown_commands(text) == [
        (3, "mmcd-model fit --data d --out r"),
        (5, "mmcd-data ingest x --out y"),
        (1, "mmcd-data split DATASET --case A¦B [--solo]"),
        (7, "mmcd-data ..."),
        (7, "mmcd-model eval --ckpt c"),
    ]
    known = {
        "mmcd-data": {"split": {"--case", "--solo"}, "ingest": {"--out"}},
        "mmcd-model": {"fit": {"--data", "--out"}},
    }
    assert problems_of("mmcd-data split DATASET --case A¦B [--solo]", known) == []
    assert problems_of("mmcd-data split d --cases A", known) == [
        "mmcd-data split: no option --cases"
    ]
    assert problems_of("mmcd-data splt d", known)[0].startswith("mmcd-data splt: no such")
    assert problems_of("mmcd-model fit --data=d --out r", known) == []
    assert problems_of("mmcd-data ...", known) == []


def test_the_readme_shows_commands():
    shown = shown_commands(README.read_text())
    programs = {c.split()[0] for _, c in shown}
    assert programs == set(APPS) and len(shown) > 20


@pytest.mark.parametrize("doc", [README, GUIDE], ids=["README.md", "docs/guide.md"])
@pytest.mark.parametrize("program", sorted(APPS))
def test_every_readme_command_and_option_exists(program, doc):
    known = commands()
    bad = [
        f"{doc.relative_to(ROOT)}:{line}: {problem}  ({command.strip()})"
        for line, command in shown_commands(doc.read_text())
        if command.startswith(program)
        for problem in problems_of(command, known)
    ]
    assert bad == []

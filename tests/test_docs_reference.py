"""The reference pages stay true to the code (issue 34).

- docs/cli.md names every option of every command in a flag table of that command's section, as the
  parser built by ``ergoplan.cli.build_parser`` accepts it; and every flag its tables list is one the
  command accepts.
- docs/files.md has a row for every key the problem-file loader accepts in the key table of that key's
  section (``problem.*_KEYS``, the sets its ``Checker.known`` calls check; the ``[geo]`` table's read from
  the loader's own refusal), and for every key of the sweep file (``sweep.SWEEP_KEYS``, ``sweep.GRID_KEYS``).
- Every relative link of README.md and docs/*.md resolves to a file, and a ``#anchor`` to a heading of the
  target, slugged as GitHub does.
"""
from __future__ import annotations

import argparse
import re
import unicodedata
from pathlib import Path
from urllib.parse import unquote

import pytest

from ergoplan import problem as P
from ergoplan import sweep as S
from ergoplan.cli import build_parser
from ergoplan.errors import ProblemError

ROOT = Path(__file__).resolve().parent.parent
DOCS = ROOT / "docs"
CLI_MD = DOCS / "cli.md"
FILES_MD = DOCS / "files.md"


# ---------------------------------------------------------------------------------------------
# Markdown: fences, headings, sections, slugs
# ---------------------------------------------------------------------------------------------
FENCE = re.compile(r"^\s*(```|~~~)")
ATX = re.compile(r"^(#{1,6})\s+(.*?)\s*#*\s*$")


def prose_lines(text: str) -> list[tuple[int, str]]:
    """(line number, line) of the lines outside fenced code blocks (a TOML comment is no heading)."""
    out, fenced = [], False
    for n, line in enumerate(text.splitlines(), start=1):
        if FENCE.match(line):
            fenced = not fenced
            continue
        if not fenced:
            out.append((n, line))
    return out


def headings(text: str) -> list[tuple[int, int, str]]:
    """(line number, level, text) of every ATX heading outside code blocks, and of setext ones."""
    lines = prose_lines(text)
    found = []
    for i, (n, line) in enumerate(lines):
        m = ATX.match(line)
        if m:
            found.append((n, len(m.group(1)), m.group(2)))
            continue
        if i + 1 < len(lines) and lines[i + 1][0] == n + 1 and line.strip() and not line.lstrip().startswith(
                ("|", "-", "*", ">")):
            under = lines[i + 1][1].strip()
            if re.fullmatch(r"=+", under):
                found.append((n, 1, line.strip()))
            elif re.fullmatch(r"-+", under):
                found.append((n, 2, line.strip()))
    return found


def slug(heading: str) -> str:
    """GitHub's anchor of a heading: the rendered text (links and code marks dropped) in lower case,
    every character but letters, marks, digits, connector punctuation (_), spaces and hyphens removed,
    spaces turned into hyphens."""
    text = re.sub(r"!?\[([^\]]*)\]\([^)]*\)", r"\1", heading)      # [text](url) -> text
    text = re.sub(r"<[^>`]*>", "", text) if "`" not in text else text  # bare HTML tags render as nothing
    text = text.replace("`", "").replace("*", "").strip().lower()
    keep = [c for c in text if c in " -" or unicodedata.category(c)[0] in "LMN" or unicodedata.category(c) == "Pc"]
    return "".join(keep).replace(" ", "-")


def anchors(text: str) -> set[str]:
    """The anchors of a Markdown file: heading slugs (a repeated slug gets -1, -2, … as on GitHub) and
    explicit ``<a name=…>`` / ``id=…`` anchors."""
    seen: dict[str, int] = {}
    out = set()
    for _, _, h in headings(text):
        s = slug(h)
        if s in seen:
            seen[s] += 1
            out.add(f"{s}-{seen[s]}")
        else:
            seen[s] = 0
            out.add(s)
    out |= set(re.findall(r"""<a\s+(?:name|id)=["']([^"']+)["']""", text))
    return out


def section(text: str, match) -> str | None:
    """The text of the first section whose heading satisfies ``match(heading text)``, up to the next
    heading of the same or a higher level (None if there is none)."""
    lines = text.splitlines()
    hs = headings(text)
    for i, (n, level, h) in enumerate(hs):
        if match(h):
            end = next((m for m, lv, _ in hs[i + 1:] if lv <= level), len(lines) + 1)
            return "\n".join(lines[n - 1:end - 1])
    return None


# ---------------------------------------------------------------------------------------------
# (a) every option of every command is in docs/cli.md, in that command's section
# ---------------------------------------------------------------------------------------------
def _options(parser: argparse.ArgumentParser) -> list[str]:
    return [s for a in parser._actions for s in a.option_strings if s not in ("-h", "--help")]


def command_parsers() -> dict[str, argparse.ArgumentParser]:
    parser = build_parser()
    subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    assert len(subs) == 1, "ergoplan's parser should have one set of subcommands"
    return dict(subs[0].choices)


COMMANDS = sorted(command_parsers())


def table_flags(text: str) -> set[str]:
    """The flags the first column of the Markdown tables in ``text`` names, in backticks: `--flag`,
    `--flag VALUE`, `--flag on\\|off` (one cell may name several)."""
    flags = set()
    for line in text.splitlines():
        if line.startswith("|"):
            first = re.split(r"(?<!\\)\|", line.strip().strip("|"))[0]
            flags |= set(re.findall(r"`(--?[A-Za-z][\w-]*)", first))
    return flags


def command_section(command: str) -> str | None:
    return section(CLI_MD.read_text(), lambda h: h.strip() == f"`ergoplan {command}`")


def test_cli_md_names_the_top_level_options():
    text = section(CLI_MD.read_text(), lambda h: h.strip().lower() == "synopsis")
    assert text is not None, "docs/cli.md: no 'Synopsis' section for the options of 'ergoplan' itself"
    missing = [f for f in _options(build_parser()) if f not in table_flags(text)]
    assert not missing, f"docs/cli.md, 'Synopsis': 'ergoplan' option(s) {missing} missing from its flag table"


@pytest.mark.parametrize("command", COMMANDS)
def test_cli_md_names_every_option_of_the_command(command):
    text = command_section(command)
    assert text is not None, f"docs/cli.md: no section '## `ergoplan {command}`' for the command {command!r}"
    missing = [f for f in _options(command_parsers()[command]) if f not in table_flags(text)]
    assert not missing, (f"docs/cli.md, section `ergoplan {command}`: option(s) {missing} of 'ergoplan {command}' "
                         f"missing (a row `--flag …` in the section's flag table)")


@pytest.mark.parametrize("command", COMMANDS)
def test_cli_md_flag_tables_list_only_accepted_options(command):
    """The reverse: a flag in the first column of the section's tables is one the command accepts."""
    text = command_section(command)
    assert text is not None, f"docs/cli.md: no section for {command!r}"
    stale = sorted(table_flags(text) - set(_options(command_parsers()[command])))
    assert not stale, f"docs/cli.md, section `ergoplan {command}`: {stale} listed but not accepted by 'ergoplan {command}'"


# ---------------------------------------------------------------------------------------------
# (b) every key the loader accepts is in docs/files.md
# ---------------------------------------------------------------------------------------------
def geo_keys() -> frozenset[str]:
    """The ``[geo]`` table's keys, from the loader's own refusal of an unknown one (``geo.keys`` checks them)."""
    with pytest.raises(ProblemError) as info:
        P.problem_from_dict({"geo": {"__not_a_key__": 1}}, "<docs-test>")
    m = re.search(r"geo\.__not_a_key__: unknown key, expected one of (.*)$", str(info.value))
    assert m, f"the loader refused [geo] otherwise than expected: {info.value}"
    return frozenset(m.group(1).split(", "))


#: Each table of a problem file and every key it accepts (the GEO_* ones only with [geo]).
PROBLEM_TABLES = {
    "domain": P.DOMAIN_KEYS,
    "components": P.COMPONENT_KEYS | P.GEO_COMPONENT_KEYS,
    "reference": P.REFERENCE_KEYS | P.GEO_REFERENCE_KEYS,
    "holes": P.HOLES_KEYS,
    "nogo": P.NOGO_KEYS | P.GEO_NOGO_KEYS,
    "agents": P.AGENTS_KEYS,
    "greedy": P.GREEDY_KEYS,
    "run": P.RUN_KEYS,
    "smc": P.SMC_KEYS,
    "mpc": P.MPC_KEYS,
    "ensemble": P.ENSEMBLE_KEYS,
    "geo": None,   # read from the loader: geo_keys()
}
PLAIN_TOP_KEYS = sorted(P.TOP_KEYS - set(PROBLEM_TABLES))   # "name"


def table_section(table: str) -> str | None:
    return section(FILES_MD.read_text(), lambda h: f"`[{table}]`" in h or f"`[[{table}]]`" in h)


def rows(text: str) -> set[str]:
    """The keys (first cells, in backticks) of the Markdown tables in ``text``."""
    out = set()
    for line in text.splitlines():
        if line.startswith("|"):
            m = re.match(r"\|\s*`([\w.]+)`\s*\|", line)
            if m:
                out.add(m.group(1))
    return out


def missing_keys(table: str, keys, text: str) -> list[str]:
    """The keys that are not a row (`key` or `table.key`) of a table in the table's section."""
    listed = rows(text)
    return sorted(k for k in keys if k not in listed and f"{table}.{k}" not in listed)


def test_every_top_level_table_is_known_to_this_test():
    unknown = sorted(P.TOP_KEYS - set(PROBLEM_TABLES) - {"name"})
    assert not unknown, (f"problem.TOP_KEYS has new table(s) {unknown}: add each to PROBLEM_TABLES with its "
                         f"keys constant, and a section with its key table to docs/files.md")


@pytest.mark.parametrize("table", sorted(PROBLEM_TABLES))
def test_files_md_documents_every_key_of_the_table(table):
    keys = PROBLEM_TABLES[table] if PROBLEM_TABLES[table] is not None else geo_keys()
    assert keys, f"no keys found for [{table}]"
    text = table_section(table)
    assert text is not None, f"docs/files.md: no section headed `[{table}]` (or `[[{table}]]`) for the problem table"
    missing = missing_keys(table, keys, text)
    assert not missing, (f"docs/files.md: key(s) {[f'{table}.{k}' for k in missing]} that the loader accepts are "
                         f"not documented (a row `key` in the key table of the `[{table}]` section)")


def test_files_md_documents_the_top_level_keys():
    text = section(FILES_MD.read_text(), lambda h: h.strip().lower() == "top level")
    assert text is not None, "docs/files.md: no 'Top level' section for the problem file's top-level keys"
    missing = [k for k in PLAIN_TOP_KEYS if k not in rows(text)]
    assert not missing, f"docs/files.md: top-level key(s) {missing} not in the 'Top level' table"


def test_files_md_documents_every_sweep_key():
    text = section(FILES_MD.read_text(), lambda h: h.strip().lower() == "sweep file")
    assert text is not None, "docs/files.md: no 'Sweep file' section"
    listed = rows(text)
    missing = [f"{k}" for k in sorted(S.SWEEP_KEYS) if k not in listed]
    missing += [f"grid.{k}" for k in sorted(S.GRID_KEYS) if k not in listed and f"grid.{k}" not in listed]
    assert not missing, f"docs/files.md, 'Sweep file': sweep key(s) {missing} that the sweep loader accepts are missing"


def test_key_constants_are_the_loaders():
    """The constants are what the loader checks: an unknown key's refusal lists exactly them."""
    with pytest.raises(ProblemError) as info:
        P.problem_from_dict({"__not_a_key__": 1}, "<docs-test>")
    assert str(info.value).endswith(", ".join(sorted(P.TOP_KEYS)))
    with pytest.raises(ProblemError) as info:
        P.problem_from_dict({"run": {"__not_a_key__": 1}}, "<docs-test>")
    assert str(info.value).endswith(", ".join(sorted(P.RUN_KEYS)))
    with pytest.raises(ProblemError) as info:
        S.sweep_from_dict({"__not_a_key__": 1}, "<docs-test>")
    assert str(info.value).endswith(", ".join(sorted(S.SWEEP_KEYS)))


# ---------------------------------------------------------------------------------------------
# (c) every relative link of README.md and docs/*.md resolves
# ---------------------------------------------------------------------------------------------
INLINE_LINK = re.compile(r"!?\[(?:[^\[\]]|\[[^\]]*\])*\]\(\s*<?([^)\s>]+)>?(?:\s+[\"'(][^)]*)?\)")
REFERENCE_LINK = re.compile(r"^\s{0,3}\[[^\]]+\]:\s*<?(\S+?)>?(?:\s+.*)?$")


def links(text: str) -> list[tuple[int, str]]:
    """(line number, target) of every inline, image and reference link outside code."""
    out = []
    for n, line in prose_lines(text):
        line = re.sub(r"(`+)(?:(?!\1).)+?\1", "", line)   # code spans hold no links
        out += [(n, m.group(1)) for m in INLINE_LINK.finditer(line)]
        m = REFERENCE_LINK.match(line)
        if m:
            out.append((n, m.group(1)))
    return out


def broken_links(md: Path) -> list[str]:
    """The relative links of ``md`` that do not resolve: a missing file, or an anchor no heading has."""
    problems = []
    for n, target in links(md.read_text()):
        if re.match(r"^[a-zA-Z][a-zA-Z0-9+.-]*:", target) or target.startswith("//"):
            continue   # http:, https:, mailto: …
        path, _, anchor = target.partition("#")
        dest = (md.parent / unquote(path)).resolve() if path else md
        shown = md.relative_to(ROOT) if md.is_relative_to(ROOT) else md.name
        where = f"{shown}:{n}: ({target})"
        if not dest.exists():
            problems.append(f"{where}: no file {dest}")
            continue
        if anchor and dest.suffix.lower() == ".md" and dest.is_file():
            if unquote(anchor).lower() not in anchors(dest.read_text()):
                problems.append(f"{where}: no heading with the anchor #{anchor} in {dest.name}")
    return problems


LINKED_PAGES = [ROOT / "README.md"] + sorted(DOCS.glob("*.md"))


@pytest.mark.parametrize("md", LINKED_PAGES, ids=lambda p: p.name)
def test_relative_links_resolve(md):
    broken = broken_links(md)
    assert not broken, "broken link(s):\n" + "\n".join(broken)


def test_slug_follows_github():
    """Headings whose GitHub anchors are known."""
    assert slug("The `--out` policy") == "the---out-policy"
    assert slug("Parallel runs: `--workers` and `--scheduler`") == "parallel-runs---workers-and---scheduler"
    assert slug("The report's `<stem>_runs/`") == "the-reports-stem_runs"
    assert slug("`sweep.json`, `sweep.csv` and `runs/`") == "sweepjson-sweepcsv-and-runs"
    assert slug("Objective: the change of V the horizon's deposits cause") == \
        "objective-the-change-of-v-the-horizons-deposits-cause"
    assert slug("Compiled functions (`jit.py`)") == "compiled-functions-jitpy"
    assert slug("Flight plans: `ergoplan export`") == "flight-plans-ergoplan-export"


def test_link_checker_finds_what_is_broken(tmp_path):
    """The checker itself: a missing file, a missing anchor and a link in a code block (ignored)."""
    (tmp_path / "other.md").write_text("# Title\n\n## A section\n\n```toml\n# not a heading\n```\n")
    page = tmp_path / "page.md"
    page.write_text("[ok](other.md#a-section) [ok](other.md) [ok](#here)\n\n# Here\n\n"
                    "[gone](missing.md) [no anchor](other.md#not-a-heading) `[code](nowhere.md)`\n"
                    "```\n[in a fence](nowhere.md)\n```\n")
    broken = broken_links(page)
    assert len(broken) == 2, broken
    assert "missing.md" in broken[0] and "#not-a-heading" in broken[1]

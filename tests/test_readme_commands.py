"""The README stays true: every ``ergoplan …`` line of its shell blocks runs and exits 0 (issue 34), its
set-up and first run sit in its first 40 lines, and it stays under 15,000 characters.

The commands of each shell block run in order, as a newcomer types them (two blocks at a time), in a scratch
folder that sees the repository's ``problems/`` (so ``out/…`` and ``reports/…`` land there), with short
horizons: ``--steps`` added where the command takes it, ``--ensemble M`` cut to 2 start sets, and a sweep file
replaced by a copy with a short ``steps``. A command that needs its predecessor's output (``export`` of a run
folder) finds it: a block is a walk-through's unit."""
from __future__ import annotations

import os
import re
import shlex
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
README = ROOT / "README.md"
SHORT_STEPS = "120"          # horizon of every command that takes --steps
SWEEP_STEPS = 60
TAKES_STEPS = {"run", "plan", "compare", "report", "animate"}


def shell_blocks(text: str) -> list[list[str]]:
    """The lines of each of the README's ```sh blocks, comments dropped, continuation lines joined."""
    blocks = []
    for block in re.findall(r"^```sh\n(.*?)^```", text, flags=re.S | re.M):
        lines, joined = [], ""
        for raw in block.splitlines():
            joined += raw.rstrip()
            if joined.endswith("\\"):
                joined = joined[:-1] + " "
                continue
            if joined.strip():
                lines.append(joined.strip())
            joined = ""
        blocks.append(lines)
    return blocks


def ergoplan_commands(text: str) -> list[list[list[str]]]:
    """Per shell block, the argument lists of its ``ergoplan`` (or ``.venv/bin/ergoplan``) lines, without the
    program; blocks without one are left out. A block is a walk-through's unit: a line may need an earlier
    line's output of the same block (``export`` a run folder), never another block's."""
    out = []
    for lines in shell_blocks(text):
        commands = []
        for line in lines:
            words = shlex.split(line, comments=True)
            if words and Path(words[0]).name == "ergoplan":
                commands.append(words[1:])
        if commands:
            out.append(commands)
    return out


def shortened(args: list[str], scratch: Path, tag: str = "") -> list[str]:
    """``args`` with the test's short horizons (module docstring)."""
    args = list(args)
    if args and args[0] in TAKES_STEPS and "--steps" not in args:
        args += ["--steps", SHORT_STEPS]
    if "--ensemble" in args:
        args[args.index("--ensemble") + 1] = "2"
    if args and args[0] == "sweep":
        source = (scratch / args[1]).resolve()
        text = source.read_text(encoding="utf-8")
        problem = re.search(r'^problem = "(.*)"', text, flags=re.M).group(1)
        text = re.sub(r'^problem = ".*"', lambda _: f'problem = "{(source.parent / problem).as_posix()}"\n'
                      f"steps = {SWEEP_STEPS}", text, count=1, flags=re.M)
        copy = scratch / f"short{tag}.sweep.toml"
        copy.write_text(text, encoding="utf-8")
        args[1] = str(copy)
    return args


def test_readme_size_and_first_lines():
    text = README.read_text(encoding="utf-8")
    assert len(text) <= 15_000, f"README.md is {len(text)} characters, the limit is 15,000"
    head = "\n".join(text.splitlines()[:40])
    for needed in ("make install", "make test", "ergoplan run"):
        assert needed in head, f"README.md's first 40 lines lack {needed!r}"


def test_shell_blocks_parser():
    text = ("x\n```sh\n.venv/bin/ergoplan run p.toml \\\n  --out o   # a comment\nmake test\n```\n"
            "```toml\nergoplan = 1\n```\n```sh\nmake install\n```\n```sh\nergoplan check q.toml\n```\n")
    assert ergoplan_commands(text) == [[["run", "p.toml", "--out", "o"]], [["check", "q.toml"]]]


@pytest.mark.early
def test_readme_commands_exit_0(tmp_path):
    blocks = ergoplan_commands(README.read_text(encoding="utf-8"))
    assert sum(map(len, blocks)) >= 8, "the README's walk-throughs should hold their commands in ```sh blocks"
    (tmp_path / "problems").symlink_to(ROOT / "problems", target_is_directory=True)
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))

    def run_block(i: int, commands: list[list[str]]) -> list[str]:
        failures = []
        for args in commands:
            run = shortened(args, tmp_path, tag=str(i))
            done = subprocess.run([sys.executable, "-m", "ergoplan", *run, *(["--quiet"] if _quiet(run) else [])],
                                  cwd=tmp_path, env=env, capture_output=True, text=True, timeout=900)
            if done.returncode != 0:
                failures.append(f"README command `ergoplan {shlex.join(args)}` exited {done.returncode}:\n"
                                f"{done.stderr[-2000:]}")
                break   # the block's later lines may need this one's output
        return failures

    # the blocks are independent: two at a time (the machine's two cores), each block's lines in order
    with ThreadPoolExecutor(max_workers=2) as pool:
        failures = [f for fs in pool.map(run_block, range(len(blocks)), blocks) for f in fs]
    assert not failures, "\n".join(failures)


def _quiet(args: list[str]) -> bool:
    """Whether the command takes --quiet (the progress bar is noise in a test's log)."""
    return bool(args) and args[0] in {"run", "compare", "sweep"} and "--quiet" not in args


@pytest.mark.parametrize("args, expected", [
    (["run", "p.toml"], ["run", "p.toml", "--steps", SHORT_STEPS]),
    (["run", "p.toml", "--steps", "9"], ["run", "p.toml", "--steps", "9"]),
    (["compare", "p.toml", "--ensemble", "20"], ["compare", "p.toml", "--ensemble", "2", "--steps", SHORT_STEPS]),
    (["export", "out/x", "--out", "y"], ["export", "out/x", "--out", "y"]),
])
def test_shortened(args, expected, tmp_path):
    assert sorted(shortened(args, tmp_path)) == sorted(expected)

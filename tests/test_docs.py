"""The docs say what the code does: generated parts match their sources, links resolve, the README's
commands, options, endpoints and settings exist.

- docs/teaching.md and the README's lesson table are what scripts/make_teaching.py makes from the
  lesson declarations.
- The README is at most 20,000 characters, and its first two commands are `make serve` and
  `make test`.
- Every relative link in README.md and docs/*.md points to a file that exists (and, for a link
  into a Markdown file, to a heading or id it has).
- Every option of a `tetherlab ...` command the README quotes is an option of that command in the
  CLI's parser (`app.cli.build_parser`), and each listed choice is one it accepts.
- Every endpoint in the README's API table is in the app's OpenAPI with that method.
- Every `TETHERLAB_*` variable the README names is a setting or is read by the app.
"""

from __future__ import annotations

import argparse
import importlib.util
import re
import shlex
from functools import cache
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
DOCS = sorted((ROOT / "docs").glob("*.md"))
README_MAX_CHARS = 20_000
COMMANDS = ("run", "sweep", "bench", "serve")


@cache
def make_teaching():
    """scripts/make_teaching.py as a module (scripts/ is not a package)."""
    spec = importlib.util.spec_from_file_location("make_teaching", ROOT / "scripts/make_teaching.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def readme() -> str:
    return README.read_text(encoding="utf-8")


def strip_code_blocks(text: str) -> str:
    """``text`` without its fenced code blocks (links in code are not links)."""
    return re.sub(r"^```.*?^```", "", text, flags=re.S | re.M)


def code_blocks(text: str) -> list[str]:
    return re.findall(r"^```[^\n]*\n(.*?)^```", text, flags=re.S | re.M)


# ------------------------------------------------------------------------------------------------
# generated parts
# ------------------------------------------------------------------------------------------------

def test_teaching_and_the_lesson_table_are_what_the_declarations_give():
    teaching, expected_readme = make_teaching().generate()
    path = ROOT / "docs" / "teaching.md"
    assert path.exists(), "docs/teaching.md is missing: run scripts/make_teaching.py"
    assert path.read_text(encoding="utf-8") == teaching, \
        "docs/teaching.md differs from the lesson declarations: run scripts/make_teaching.py"
    assert readme() == expected_readme, \
        "the README's lesson table differs from the declarations: run scripts/make_teaching.py"


def test_teaching_holds_every_lesson_part():
    """Each lesson's title, steps, watch lines, questions and claim texts appear in the guide."""
    from sim_core import lessons

    teaching, _ = make_teaching().generate()
    words = " ".join(teaching.split())  # the guide wraps its lines
    assert lessons.NAMES, "no lessons declared"
    for name in lessons.NAMES:
        lesson = lessons.get(name)
        assert f'id="{make_teaching().anchor(name)}"' in teaching
        for text in (lesson.title, *lesson.steps, *lesson.watch, *lesson.questions):
            assert " ".join(text.split()) in words, f"{name}: {text[:40]!r} is not in teaching.md"
        for claim in lesson.claims:
            assert claim.text.replace("|", "\\|") in teaching, f"{name}: a claim is missing"
        assert len(lesson.questions) >= 2, f"{name}: a lesson asks two or three questions"


def test_render_table_replaces_only_the_marked_block():
    mt = make_teaching()
    text = f"intro\n{mt.TABLE_BEGIN}\nold\nlines\n{mt.TABLE_END}\noutro\n"
    out = mt.readme_with_table(text, "| new |")
    assert out == f"intro\n{mt.TABLE_BEGIN}\n| new |\n{mt.TABLE_END}\noutro\n"
    with pytest.raises(ValueError, match="markers"):
        mt.readme_with_table("no markers here", "| new |")


def test_claim_words():
    mt = make_teaching()
    assert mt.claim_args({"channel": "roll", "flight": "twin", "t0_s": 5.0, "t1_s": 80.0}) \
        == "roll, the twin, 5-80 s"
    assert mt.claim_args({"channel": "roll", "flight": "flight"}) == "roll"
    assert mt.claim_args({"bit": "attitude", "t0_s": 2.0}) == "attitude, 2 s to the end"
    assert mt.claim_args({"bit": "band", "t1_s": 30.0}) == "band, up to 30 s"
    assert mt.expected({"op": "<", "value": 0.035, "unit": "rad"}) == "< 0.035 rad"
    assert mt.expected({"op": ">=", "value": 3.0, "unit": ""}) == ">= 3"
    assert mt.duration_text(80.0) == "80 s"
    assert mt.duration_text(600.0) == "600 s (10 min)"


# ------------------------------------------------------------------------------------------------
# the README's shape
# ------------------------------------------------------------------------------------------------

def test_readme_is_short():
    size = len(readme())
    assert size <= README_MAX_CHARS, f"README.md has {size} characters (at most {README_MAX_CHARS})"


def test_readme_first_commands_serve_and_test():
    """`.ci/run` calls `make test`; a new user starts with `make serve`."""
    first = [line.split("#")[0].strip() for block in code_blocks(readme())
             for line in block.splitlines() if line.strip()]
    assert first[:2] == ["make serve", "make test"]


# ------------------------------------------------------------------------------------------------
# links
# ------------------------------------------------------------------------------------------------

def github_slug(heading: str) -> str:
    """The anchor GitHub gives a heading: lower case, punctuation dropped, spaces as hyphens."""
    text = re.sub(r"[`*_]", "", heading.strip().lower())
    text = re.sub(r"[^\w\- ]", "", text)
    return text.replace(" ", "-")


def anchors(path: Path) -> set[str]:
    text = strip_code_blocks(path.read_text(encoding="utf-8"))
    found = {github_slug(h) for h in re.findall(r"^#{1,6}\s+(.+?)\s*#*$", text, flags=re.M)}
    found |= set(re.findall(r'\bid="([^"]+)"', text))
    return found


def relative_links(path: Path) -> list[str]:
    text = strip_code_blocks(path.read_text(encoding="utf-8"))
    text = re.sub(r"`[^`\n]*`", "", text)
    links = re.findall(r"\]\(([^)\s]+)(?:\s+\"[^\"]*\")?\)", text)
    links += re.findall(r'\b(?:src|href)="([^"]+)"', text)
    return [link for link in links if not re.match(r"^[a-z][a-z0-9+.-]*:", link, flags=re.I)]


@pytest.mark.parametrize("doc", [README, *DOCS], ids=lambda p: p.name)
def test_relative_links_resolve(doc):
    problems = []
    for link in relative_links(doc):
        target, _, fragment = link.partition("#")
        file = (doc.parent / target).resolve() if target else doc
        if not file.exists():
            problems.append(f"{link}: no such file")
        elif fragment and file.suffix == ".md" and fragment not in anchors(file):
            problems.append(f"{link}: no such heading in {file.name}")
    assert not problems, f"{doc.name}: " + "; ".join(problems)


def test_docs_exist():
    names = {p.name for p in DOCS}
    assert {"design.md", "benchmarks.md", "teaching.md"} <= names


# ------------------------------------------------------------------------------------------------
# the command line
# ------------------------------------------------------------------------------------------------

@cache
def subparsers() -> dict[str, argparse.ArgumentParser]:
    from app.cli import build_parser

    parser = build_parser()
    action = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return dict(action.choices)


def quoted_commands(text: str) -> list[list[str]]:
    """Every `tetherlab ...` command in the README: code block lines (with continuations) and
    inline code, as shell words."""
    commands = []
    for block in code_blocks(text):
        joined = re.sub(r"\\\n", " ", block)
        for line in joined.splitlines():
            line = line.split("#", 1)[0]
            line = re.sub(r"^\s*(?:\.venv/bin/)?", "", line)
            if line.startswith("tetherlab "):
                commands.append(shlex.split(line))
    for span in re.findall(r"`([^`\n]+)`", strip_code_blocks(text)):
        if span.startswith("tetherlab "):
            commands.append(shlex.split(span.replace("[", " ").replace("]", " ")))
    return commands


def prose_options(text: str) -> list[tuple[str, str]]:
    """``(command, option text)`` for each inline ``--option`` in a paragraph that starts with
    the command's name in bold (``**run** ...``)."""
    found = []
    for paragraph in re.split(r"\n\s*\n", strip_code_blocks(text)):
        m = re.match(r"\*\*(\w+)\*\*", paragraph.strip())
        if m and m.group(1) in COMMANDS:
            found += [(m.group(1), span) for span in re.findall(r"`(--[^`]+)`", paragraph)]
    return found


def check_option(command: str, text: str) -> str | None:
    """Why ``text`` (``--name``, ``--name=value`` or ``--name a|b``) is not an option of
    ``command``; None if it is."""
    parser = subparsers()[command]
    parts = re.split(r"[\s=]", text, maxsplit=1)
    option = parts[0]
    rest = parts[1] if len(parts) > 1 else ""
    action = parser._option_string_actions.get(option)
    if action is None:
        return f"tetherlab {command}: no option {option}"
    if action.choices is not None and "|" in rest:
        bad = [c for c in rest.split("|") if c not in action.choices]
        if bad:
            return f"tetherlab {command} {option}: no choice {', '.join(bad)}"
    return None


def test_readme_commands_use_real_options():
    commands = quoted_commands(readme())
    assert {c[1] for c in commands if len(c) > 1} >= set(COMMANDS), \
        "the README shows every command"
    problems = []
    for words in commands:
        command = words[1]
        if command not in subparsers():
            problems.append(f"no command tetherlab {command}")
            continue
        problems += [check_option(command, w) for w in words[2:] if w.startswith("--")]
    problems += [check_option(command, text) for command, text in prose_options(readme())]
    problems = [p for p in problems if p]
    assert not problems, "; ".join(problems)


def test_option_checker_refuses_unknown_options_and_choices():
    assert check_option("run", "--seed") is None
    assert check_option("run", "--plant linear|nonlinear") is None
    assert "no option" in check_option("run", "--no-such-option")
    assert "no choice" in check_option("run", "--plant linear|warp")
    assert "no option" in check_option("serve", "--grid")


def test_first_sweep_example_shows_where_adaptation_pays():
    """The README's first sweep varies tether density and the motor limit on heavy-tether."""
    sweeps = [c for c in quoted_commands(readme()) if c[1:2] == ["sweep"]]
    first = " ".join(sweeps[0])
    assert "--scenario heavy-tether" in first
    assert "--grid tether_density_kg_per_m=" in first and "--grid omega_max_radps=" in first


# ------------------------------------------------------------------------------------------------
# the API and the settings
# ------------------------------------------------------------------------------------------------

def api_table(text: str) -> list[tuple[str, str]]:
    """``(METHOD, path)`` of every row of the README's API table."""
    section = text.split("## The API", 1)[1].split("\n## ", 1)[0]
    rows = [line for line in section.splitlines() if line.startswith("| `")]
    found = []
    for row in rows:
        first_cell = row.split(" | ", 1)[0]
        found += re.findall(r"`(GET|POST|PATCH|PUT|DELETE) (/[^`?\s]*)", first_cell)
    return found


def test_api_table_endpoints_are_in_the_openapi():
    from app.main import create_app
    from app.settings import Settings

    paths = create_app(Settings(viser=False)).openapi()["paths"]
    rows = api_table(readme())
    assert len(rows) >= 20, "the README's API table lists the endpoints"
    missing = [f"{m} {p}" for m, p in rows if m.lower() not in paths.get(p, {})]
    assert not missing, "not in the app's OpenAPI: " + ", ".join(missing)


def test_settings_the_readme_names_exist():
    from app.settings import Settings

    fields = {"TETHERLAB_" + name.upper() for name in Settings.model_fields}
    source = "\n".join(p.read_text(encoding="utf-8") for p in (ROOT / "app").rglob("*.py"))
    named = set(re.findall(r"\bTETHERLAB_[A-Z_]+[A-Z]\b", readme()))
    assert named, "the README names the settings"
    unknown = sorted(v for v in named if v not in fields and f'"{v}"' not in source)
    assert not unknown, "not a setting the app reads: " + ", ".join(unknown)


def test_every_setting_is_in_the_readme():
    from app.settings import Settings

    named = set(re.findall(r"\bTETHERLAB_[A-Z_]+[A-Z]\b", readme()))
    missing = sorted("TETHERLAB_" + n.upper() for n in Settings.model_fields
                     if "TETHERLAB_" + n.upper() not in named)
    assert not missing, "settings the README's table leaves out: " + ", ".join(missing)

"""The documentation says what the code does: README's settings table is the one generated from Settings,
its test command is the one CI runs, the defaults it states are the code's, every path the docs name
exists, and every design text the code cites is in the repository (docs/design.md)."""
from __future__ import annotations

import importlib.util
import inspect
import re
from pathlib import Path

from service.client import StreamSession
from service.config import Settings
from tests.support import REPO

README = (REPO / "README.md").read_text()
DESIGN = (REPO / "docs" / "design.md").read_text()
BENCHMARKS = (REPO / "benchmarks" / "README.md").read_text()

_spec = importlib.util.spec_from_file_location("settings_table", REPO / "scripts" / "settings_table.py")
settings_table = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(settings_table)


def test_the_readme_settings_table_is_the_generated_one():
    generated = settings_table.table()
    assert settings_table.readme_table(README) == generated, (
        "README.md's settings table differs from `python scripts/settings_table.py`: paste its output "
        f"between the markers {settings_table.BEGIN!r} and {settings_table.END!r}")


def test_the_generated_table_has_every_setting_once_and_real_flags():
    rows = settings_table.table().splitlines()[2:]
    assert [r.split("|")[1].strip(" `") for r in rows] == list(Settings.model_fields)
    flags = {f for fs in settings_table.flags_by_setting().values() for f in fs}
    named = {f for r in rows for f in re.findall(r"`(--[a-z0-9-]+)`", r.split("|")[3])}
    assert named and named <= flags, named - flags
    secret = next(r for r in rows if r.startswith("| `session_store_secret`"))
    assert "environment only" in secret.split("|")[3]  # a secret on the command line shows in `ps`


def test_the_readme_test_command_is_what_ci_runs():
    assert "bash scripts/test.sh" in (REPO / ".ci" / "run").read_text()
    assert re.search(r"`bash scripts/test.sh` is the test command", README)
    assert (REPO / "scripts" / "test.sh").exists()


def test_the_defaults_the_readme_states_are_the_codes():
    ttl = Settings.model_fields["session_ttl_s"].default
    assert f"**{ttl:g} s**" in README and "--session-ttl-s" in README and "VPRLOC_SESSION_TTL_S" in README
    resume = inspect.signature(StreamSession.__init__).parameters["resume"].default
    assert f"(`resume={resume}`)" in README


def _named_paths(text: str) -> set[str]:
    """Repository paths a document names in backticks: files with an extension under our top folders."""
    tops = "service|tests|scripts|benchmarks|docs|deploy|proto|migrations|\\.ci"
    return {m for m in re.findall(rf"`((?:{tops})/[\w./-]*\w)`", text) if "<" not in m and "*" not in m}


def test_every_path_the_docs_name_exists():
    missing = []
    for name, text in (("README.md", README), ("docs/design.md", DESIGN), ("benchmarks/README.md", BENCHMARKS)):
        base = REPO / "benchmarks" / "results" if name == "benchmarks/README.md" else REPO
        for path in sorted(_named_paths(text)):
            if not (REPO / path).exists() and not (base / path).exists():
                missing.append(f"{name}: {path}")
    assert missing == []


def test_every_test_file_the_code_names_exists():
    named = {(path.relative_to(REPO), m) for path in (REPO / "service").rglob("*.py")
             for m in re.findall(r"tests/[\w/]+\.py", path.read_text())}
    assert sorted(f"{where}: {m}" for where, m in named if not (REPO / m).exists()) == []


def test_every_path_of_the_readme_layout_exists():
    layout = README.split("## Layout", 1)[1].split("```")[1]
    named = set(re.findall(r"(?<![\w/])((?:service|tests|scripts|benchmarks|docs|deploy|proto)/[\w./]*)", layout))
    assert len(named) >= 10, named
    assert sorted(p for p in named if not (REPO / p).exists()) == []


def test_every_benchmark_command_and_result_exists():
    scripts = set(re.findall(r"python (benchmarks/[\w/]+\.py)", BENCHMARKS))
    results = set(re.findall(r"`([\w/]+\.json)`", BENCHMARKS))
    assert len(scripts) >= 20 and len(results) >= 20
    assert sorted(s for s in scripts if not (REPO / s).exists()) == []
    assert sorted(r for r in results if not (REPO / "benchmarks" / "results" / r).exists()
                  and not (REPO / r).exists()) == []


def _design_headings() -> set[str]:
    return {h.strip() for h in re.findall(r"(?m)^#{2,4} (.+)$", DESIGN)}


def test_the_code_cites_design_text_that_is_in_the_repository():
    headings, bad = _design_headings(), []
    sources = [p for top in ("service", "tests", "benchmarks", "scripts") for p in (REPO / top).rglob("*.py")]
    for path in sorted(p for p in sources if p != Path(__file__).resolve()):
        text = path.read_text()
        where = path.relative_to(REPO)
        if re.search(r"ALGORITHMS\.md|DESIGN\.md|STYLE\.md|issue notes", text):
            bad.append(f"{where}: cites a file outside the repository")
        for section in re.findall(r'``docs/design\.md``[,:]? "([^"]+)"', text):
            if section not in headings:
                bad.append(f"{where}: docs/design.md has no section {section!r}")
    assert bad == []

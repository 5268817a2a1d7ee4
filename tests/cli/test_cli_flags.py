"""Every setting is a flag of `vprloc serve` (generated from service.config.Settings), and every `vprloc`
command line and every flag the README names exists in the real parser (issue 26)."""
from __future__ import annotations

import argparse
import re
import shlex

import pytest

from service.cli import build_parser
from service.cli.parsing import every_parser
from service.cli.settings import NOT_SERVE_FLAGS as _NOT_SERVE_FLAGS
from service.cli.settings import settings_from as _settings
from service.config import Settings
from tests.support import REPO

README = (REPO / "README.md").read_text()


def _serve_parser() -> argparse.ArgumentParser:
    return next(p for p in every_parser(build_parser()) if p.prog.endswith(" serve"))


def test_every_server_setting_is_a_flag_of_serve():
    flags = _serve_parser()._option_string_actions
    missing = [name for name in Settings.model_fields if name not in _NOT_SERVE_FLAGS
               and "--" + name.replace("_", "-") not in flags]
    assert missing == []
    for named in ("--max-sessions", "--max-frame-pixels", "--max-frame-bytes", "--session-ttl-s", "--serve-maps",
                  "--version-watch-s", "--default-techniques"):
        assert named in flags, named


def test_the_generated_flags_reach_the_settings(tmp_path):
    args = build_parser().parse_args(
        ["serve", "--data-dir", str(tmp_path), "--max-sessions", "3", "--session-ttl-s", "7.5", "--serve-maps",
         "a,b", "--default-techniques", "hog,sad", "--version-watch-s", "2", "--max-frame-pixels", "4096",
         "--max-frame-bytes", "2048", "--no-auth"])
    settings = _settings(args)
    assert (settings.max_sessions, settings.session_ttl_s, settings.serve_maps, settings.default_techniques,
            settings.version_watch_s, settings.max_frame_pixels, settings.max_frame_bytes) == (
        3, 7.5, ("a", "b"), ("hog", "sad"), 2.0, 4096, 2048)
    assert _settings(build_parser().parse_args(["serve"])).max_sessions == Settings().max_sessions  # untouched


def test_a_bad_generated_flag_value_is_one_line(capsys):
    from service.cli import main

    with pytest.raises(SystemExit) as exited:
        main(["serve", "--max-sessions", "many"])
    assert exited.value.code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "--max-sessions" in err and "vprloc serve --help" in err, err


# -- the README -------------------------------------------------------------------------------------
def _code_blocks(text: str) -> list[str]:
    """The bodies of the README's fenced shell blocks (```bash, ```sh or bare ```)."""
    blocks, body, language = [], None, ""
    for line in text.splitlines():
        if line.lstrip().startswith("```"):  # fences inside list items are indented
            if body is None:
                body, language = [], line.lstrip()[3:].strip()
            else:
                if language in ("", "bash", "sh", "shell"):
                    blocks.append("\n".join(body) + "\n")
                body = None
        elif body is not None:
            body.append(line)
    return blocks


def _expand_optional(tokens: list[str]) -> list[str]:
    """``[--kind train|evaluate]`` -> ``--kind train``: each optional part taken, the first alternative."""
    out = []
    for token in tokens:
        token = token.strip("[]") if token.startswith("[") or token.endswith("]") else token
        if "|" in token and not token.startswith("{"):
            token = token.split("|")[0]
        if token:
            out.append(token)
    return out


def readme_commands() -> list[list[str]]:
    """The `vprloc ...` command lines of the README's shell blocks, as argv lists (after `vprloc`)."""
    commands = []
    for block in _code_blocks(README):
        for line in block.replace("\\\n", " ").splitlines():
            line = line.split("  #")[0].split(" # ")[0].strip()
            if "vprloc" not in line:
                continue
            for part in re.split(r";\s|\s\|\s", line):
                tokens = _expand_optional(shlex.split(part.replace("$KEY", "KEY")))
                while tokens and re.fullmatch(r"[A-Z_]+=\S*", tokens[0]):  # VAR=value vprloc ...
                    tokens = tokens[1:]
                if tokens and tokens[0] in ("jobs", "map", "keys"):  # `vprloc jobs show 7 | jobs logs 7`
                    tokens = ["vprloc", *tokens]
                if tokens[:1] == ["vprloc"]:
                    commands.append([t for t in tokens[1:] if not t.startswith(">")][: _before_redirect(tokens[1:])])
    return commands


def _before_redirect(tokens: list[str]) -> int:
    return next((i for i, t in enumerate(tokens) if t in (">", "|")), len(tokens))


def test_the_readme_has_command_lines_to_check():
    commands = readme_commands()
    assert len(commands) >= 15 and ["serve"] in commands, commands


@pytest.mark.parametrize("argv", readme_commands(), ids=lambda argv: " ".join(argv)[:60])
def test_every_readme_command_line_parses(argv):
    parser = build_parser()
    try:
        parser.parse_args(argv)
    except SystemExit as exc:
        pytest.fail(f"the README's `vprloc {' '.join(argv)}` does not parse (exit {exc.code})")


#: Flags the README names that belong to other programs: benchmark scripts (checked against their source
#: below), `ray start`, scripts/demo.sh.
_OTHER_PROGRAMS = {"--head", "--num-cpus", "--include-dashboard", "--once"}


def test_every_flag_the_readme_names_exists():
    ours = set()
    for parser in every_parser(build_parser()):
        ours |= set(parser._option_string_actions)
    scripts = "".join(p.read_text() for p in (REPO / "benchmarks").glob("*.py"))
    named = set(re.findall(r"(?<![\w-])(--[a-z][a-z0-9-]*)", README))
    # `--tls-client-cert/--tls-client-key` and `--tls-cert/--tls-key` are two flags each: both found above
    missing = sorted(f for f in named if f not in ours and f not in _OTHER_PROGRAMS and f'"{f}"' not in scripts)
    assert missing == [], f"the README names flags no parser has: {missing}"

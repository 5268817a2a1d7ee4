"""Running the vprloc command in-process and writing its input folders, for the CLI tests."""
from __future__ import annotations

from pathlib import Path

from service.cli import main


def run_cli(capsys, *args) -> tuple[int, str, str]:
    """``vprloc ARGS`` in this process: (exit code, stdout, stderr)."""
    code = main([str(a) for a in args])
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def write_files(folder: Path, files) -> Path:
    """``folder`` holding ``(name, bytes)`` files (created if needed)."""
    folder.mkdir(parents=True, exist_ok=True)
    for name, data in files:
        (folder / name).write_bytes(data)
    return folder

"""What the CLI tests share: a refusal is exit 2 and one error line naming what was wrong, no traceback."""

from __future__ import annotations

from mipstereo.cli import main


def fails(capsys, argv: list[str], *expected: str) -> str:
    """Run the CLI, expect exit 2 and one error line of the command holding every ``expected`` text, no
    traceback; the line is returned."""
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err
    lines = [line for line in err.splitlines() if "error:" in line]
    assert len(lines) == 1, err
    assert lines[0].startswith(f"mipstereo {argv[0]}: error: "), err  # its own line, not the progress bar's
    for text in expected:
        assert text in lines[0], (text, lines[0])
    return lines[0]

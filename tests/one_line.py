"""The suite's promise for bad input (README): one ``error:`` line on stderr naming the file,
exit code 2, no traceback. One assertion helper for the tests that break files on purpose."""

from __future__ import annotations


def one_line_error(capsys, code: int, *names: str) -> str:
    """The command's single stderr line; asserts exit code 2 and that the line names ``names``."""
    err = capsys.readouterr().err
    assert "Traceback" not in err, err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert code == 2 and len(lines) == 1 and lines[0].startswith("error: "), (code, err)
    for name in names:
        assert name in lines[0], (name, lines[0])
    return lines[0]

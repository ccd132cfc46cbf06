"""The tracked text files speak of the product, not of how it was made.

No numbered working sittings, no paths under the temporary folder (no reader has them), no commit hashes
(the history is in git) and no dates of work. A result is a fact with the command that reproduces it.
"""

import re
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
WORD = "ses" + "sion"  # spelled in pieces, so that this file passes its own check

PATTERNS = {
    "a working sitting": re.compile(rf"\b{WORD}s?\b", re.IGNORECASE),
    "a /tmp path": re.compile("/tmp" + "/"),
    # 7-40 hex digits with at least one digit and one letter a-f, as a word of its own: a commit hash.
    "a commit hash": re.compile(r"(?<![\w.#/-])(?=[0-9a-f]*[a-f])(?=[0-9a-f]*[0-9])[0-9a-f]{7,40}(?![\w-])"),
    "a date": re.compile(r"\b20\d\d-[01]\d-[0-3]\d\b"),
}

# (what, file, the text allowed on that line) — each with its reason.
ALLOWED = [
    # pytest's widest fixture scope has that name; it is not a working sitting.
    ("a working sitting", "tests/conftest.py", f'scope="{WORD}"'),
]
# A benchmark's date of measurement is part of its result (the machine and software of that day).
ALLOWED_FILES = {("a date", "bench/RESULTS.md")}


def findings(path: str, text: str) -> list[str]:
    """'path:line: what: the line' for every pattern found in text, less the allowed ones."""
    found = []
    for number, line in enumerate(text.splitlines(), 1):
        for what, pattern in PATTERNS.items():
            if (what, path) in ALLOWED_FILES or not pattern.search(line):
                continue
            if any(w == what and p == path and allowed in line for w, p, allowed in ALLOWED):
                continue
            found.append(f"{path}:{number}: {what}: {line.strip()[:100]}")
    return found


def tracked_text_files() -> list[tuple[str, str]]:
    try:
        names = subprocess.run(["git", "ls-files", "-z"], cwd=ROOT, capture_output=True, check=True).stdout
    except (OSError, subprocess.CalledProcessError):
        pytest.skip("not a git checkout")
    files = []
    for name in names.decode().split("\0"):
        path = ROOT / name
        if not name or not path.is_file():
            continue
        data = path.read_bytes()
        if b"\0" in data:
            continue  # binary (figures)
        try:
            files.append((name, data.decode("utf-8")))
        except UnicodeDecodeError:
            continue
    return files


def test_tracked_files_mention_no_sessions_tmp_paths_hashes_or_dates():
    found = [f for name, text in tracked_text_files() for f in findings(name, text)]
    assert not found, "\n".join(found)


def test_the_check_catches_each_pattern_and_keeps_ordinary_words():
    # Built from pieces, so that this file itself stays clean.
    planted = [f"measured in {WORD} 17 on this CPU", "see " + "/tmp" + "/mz15/s1 for the run",
               "on main " + "cce" + "ad3e" + ", the rule", "measured " + "2026" + "-12-18 at noon"]
    for line in planted:
        assert findings("docs/results.md", line), line
    ordinary = ["a decade of facade work", "SHA-256 digest " + "ab12" * 16, "colour #a1b2c3d4 and 0x1f2e3d4c",
                "version 0.12.13, seed 1001", "tmp_path / 'run'"]
    for line in ordinary:
        assert not findings("docs/results.md", line), line
    assert not findings("tests/conftest.py", f'@pytest.fixture(scope="{WORD}")')
    assert findings("tests/conftest.py", f"a {WORD} of work")
    assert not findings("bench/RESULTS.md", "Date: " + "2026" + "-12-13")

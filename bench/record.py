"""A benchmark's record: what one run measured, kept in results/bench/ as JSON, and the docs' tables rendered from
it, so that no number in docs/benchmarks.md is typed by hand.

`make bench`'s modules report their lines through `emit`; `bench.growth` and `bench.peers` save their own
measurements. `python -m bench.record` (run by each bench at its end) rewrites every block of docs/benchmarks.md
that names a record, and `tests/test_docs.py` checks that each block is its record's rendering.
"""

from __future__ import annotations

import datetime as _dt
import json
import platform
import re
import subprocess
from pathlib import Path

from capsprep.pipeline.store import atomic

ROOT = Path(__file__).resolve().parents[1]
RECORDS = ROOT / "results" / "bench"
DOC = ROOT / "docs" / "benchmarks.md"
CODE = ("capsprep", "pipeline", "train", "schemas", "bench", "pyproject.toml", "Makefile")  # what a bench runs

# The lines of the run in this process (make bench's modules print through `emit`).
LINES: list[str] = []


def emit(text: str) -> None:
    print(text, flush=True)
    LINES.append(text)


def machine() -> str:
    import psutil

    return (f"{platform.machine()}, {psutil.cpu_count()} cores, {psutil.virtual_memory().total / 2**30:.0f} GiB, "
            f"Python {platform.python_version()}")


def commit() -> str:
    """The checkout's commit, +changes when a tracked file of the code a bench runs differs from it (docs and
    records do not count): taken when a bench starts."""
    try:
        sha = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True,
                             text=True, check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(ROOT), "status", "--porcelain", "--untracked-files=no", "--", *CODE],
                               capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return sha + ("+changes" if dirty else "")


def save(name: str, command: str, data, at: str) -> Path:
    """Write results/bench/<name>.json: the command, commit `at` (`commit()` when the run started), date and
    machine of the run beside its data."""
    RECORDS.mkdir(parents=True, exist_ok=True)
    rec = {"command": command, "commit": at, "date": _dt.date.today().isoformat(), "machine": machine(),
           "data": data}
    path = RECORDS / f"{name}.json"
    atomic.write_text(path, json.dumps(rec, indent=1) + "\n")  # whole or not at all, no link followed
    return path


def load(name: str) -> dict:
    return json.loads((RECORDS / f"{name}.json").read_text())


def _header(rec: dict) -> str:
    return f"`{rec['command']}` at commit {rec['commit']}, {rec['date']}, {rec['machine']}:"


def _lines(rec: dict) -> str:
    return "\n".join(["```", *rec["data"]["lines"], "```"])


def _growth(rec: dict) -> str:
    from .growth import report

    return report(rec["data"]["sizes"], rec["data"]["kill"], rec["machine"])


def _peers(rec: dict) -> str:
    from .peers import table

    return table(rec["data"]["trajdata"], rec["data"]["capsprep"])


# by the name's first two words
RENDER = {"make-bench": _lines, "render-profile": _lines, "bench-scale": _growth, "bench-peers": _peers}
BLOCK = re.compile(r"<!-- record: (?P<name>[\w-]+) -->\n(?:.*?\n)??<!-- end of record -->", re.S)


def render(name: str) -> str:
    rec, kind = load(name), "-".join(name.split("-")[:2])
    return f"<!-- record: {name} -->\n{_header(rec)}\n\n{RENDER[kind](rec)}\n<!-- end of record -->"


def rewrite(doc: Path = DOC) -> list[str]:
    """Each record block of `doc` rendered afresh from its record (the ones whose record exists); their names."""
    text, done = doc.read_text(), []

    def sub(m: re.Match) -> str:
        if not (RECORDS / f"{m['name']}.json").is_file():
            return m[0]
        done.append(m["name"])
        return render(m["name"])

    new = BLOCK.sub(sub, text)
    if new != text:
        atomic.write_text(doc, new)
    return done


if __name__ == "__main__":
    print("docs/benchmarks.md: rewrote " + (", ".join(rewrite()) or "nothing"))

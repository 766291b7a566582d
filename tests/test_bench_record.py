"""A bench's record: saved with the command, commit, date and machine of its run, and the docs' block of it
rendered from the record alone, so a rerun of the bench (or of `python -m bench.record`) is what changes it."""

from __future__ import annotations

import json

from bench import record


def test_a_saved_record_is_rendered_into_its_block_and_only_its_block(tmp_path, monkeypatch):
    monkeypatch.setattr(record, "RECORDS", tmp_path / "bench")
    doc = tmp_path / "doc.md"
    doc.write_text("intro\n<!-- record: make-bench -->\n<!-- end of record -->\nmiddle\n"
                   "<!-- record: make-bench-other -->\nkept as it is\n<!-- end of record -->\nend\n")
    path = record.save("make-bench", "make bench", {"lines": ["loader  4005/s | memory 37872/s"]}, "abc1234")
    rec = json.loads(path.read_text())
    assert rec["command"] == "make bench" and rec["commit"] == "abc1234" and rec["machine"] == record.machine()
    assert record.rewrite(doc) == ["make-bench"]
    text = doc.read_text()
    assert "`make bench` at commit abc1234" in text and "```\nloader  4005/s | memory 37872/s\n```" in text
    assert "kept as it is" in text and text.startswith("intro\n") and text.endswith("end\n")
    assert record.rewrite(doc) == ["make-bench"] and doc.read_text() == text  # a second rewrite changes nothing


def test_the_commit_says_when_the_code_a_bench_runs_differs_from_it(tmp_path, monkeypatch):
    import subprocess

    def git(*args):
        subprocess.run(["git", "-C", str(tmp_path), *args], check=True, capture_output=True)

    (tmp_path / "bench").mkdir()
    (tmp_path / "docs").mkdir()
    (tmp_path / "bench" / "b.py").write_text("x = 1\n")
    (tmp_path / "docs" / "d.md").write_text("text\n")
    git("init", "-q")
    git("add", ".")
    git("-c", "user.name=t", "-c", "user.email=t@t", "commit", "-qm", "c")
    monkeypatch.setattr(record, "ROOT", tmp_path)
    clean = record.commit()
    assert len(clean) >= 7 and "+" not in clean
    (tmp_path / "docs" / "d.md").write_text("edited\n")  # a doc is not what a bench runs
    assert record.commit() == clean
    (tmp_path / "bench" / "b.py").write_text("x = 2\n")
    assert record.commit() == clean + "+changes"

"""A name taken from data or the environment is joined under its root by one function, which refuses what would
leave it; a number from the environment is an integer in range."""

from __future__ import annotations

from pathlib import Path

import pytest

from capsprep.pipeline.errors import CapsprepError
from capsprep.pipeline.paths import env_int, join_under


@pytest.mark.parametrize("name", ["a/../../x", "..", "/etc/passwd", "", "a//b", "./a", "a\\..\\b", "a\0b"])
def test_a_name_that_could_leave_its_root_is_refused(name):
    with pytest.raises(CapsprepError, match="refused"):
        join_under(Path("/r"), name, "object")


def test_a_plain_name_is_joined_part_by_part():
    assert join_under(Path("/r"), "sub/best.pt", "object") == Path("/r/sub/best.pt")


def test_an_environment_number_is_an_integer_in_range(monkeypatch):
    assert env_int("CAPSPREP_TEST_N", 3) == 3
    monkeypatch.setenv("CAPSPREP_TEST_N", "7")
    assert env_int("CAPSPREP_TEST_N", 3) == 7
    for bad, says in (("x", "not an integer"), ("-1", "outside 0"), (str(1 << 40), "outside 0")):
        monkeypatch.setenv("CAPSPREP_TEST_N", bad)
        with pytest.raises(CapsprepError, match=says):
            env_int("CAPSPREP_TEST_N", 3)


def _url_options():
    import click

    from capsprep.pipeline.cli import cli as capsprep_cli
    from capsprep.train.cli import cli as capstrain_cli
    from tests import cli

    for group, main in ((capsprep_cli, cli.capsprep), (capstrain_cli, cli.capstrain)):
        for name, cmd in group.commands.items():
            for p in cmd.params:
                if isinstance(p, click.Option) and p.type.name == "PATH|URL":
                    yield pytest.param(main, name, p.opts[0], id=f"{name}-{p.opts[0]}")


@pytest.mark.parametrize("main, command, option", list(_url_options()))
def test_every_option_that_takes_a_url_refuses_a_web_server_in_one_line(main, command, option):
    r = main(command, option, "https://example.org/data")
    assert r.returncode == 2 and "not a store capsprep can list and write" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1


def test_a_name_read_from_a_bucket_is_joined_under_its_prefix_or_refused():
    from capsprep.pipeline.store import location

    assert location.join_read("s3://b/p/render/val.zarr", "v/abc", "prefix") == "s3://b/p/render/val.zarr/v/abc"
    with pytest.raises(CapsprepError, match="not a plain relative name"):
        location.join_read("s3://b/p/render/val.zarr", "../../../other/v/abc", "the version prefix in its manifest")


ROOT = Path(__file__).resolve().parents[1]
PATHISH = ("dir", "root", "out", "path", "tmp", "local", "folder", "final", "store", "Path(", "cache")
# Joins whose name is not taken from data or the environment, each with why (the rest go through join_under)
FROM_CODE = {
    ("pipeline/store/commit.py", "tmp / name / keys[name]"): "zarr's own shard key of an array this run wrote",
    ("pipeline/synth/dataroot.py", "out / rec['filename']"): "the records synth itself is writing",
    ("pipeline/store/layout.py", "root / hashlib.sha256(str(out).rstrip('/').encode()).hexdigest()[:16]"):
        "16 hex digits of a hash",
}
# Environment variables read outside paths.env_int: roots the user names, and one that is no path
ENV_ROOTS = {("pipeline/config.py", "CAPSPREP_DATAROOT"), ("pipeline/config.py", "CAPSPREP_OUT"),
             ("pipeline/config.py", "CAPSPREP_VERSION"), ("pipeline/store/layout.py", "CAPSPREP_CACHE"),
             ("pipeline/progress.py", "TERM"),
             # Arrow's own choice of allocator: only whether it is set is read (Arrow reads the value)
             ("pipeline/store/parquet.py", "ARROW_DEFAULT_MEMORY_POOL"),
             # the S3 endpoint and region, and Azure's account, handed on to Icechunk's clients as botocore and adlfs
             # read them for fsspec
             *(("pipeline/store/repository.py", k) for k in ("AWS_ENDPOINT_URL_S3", "AWS_ENDPOINT_URL", "AWS_REGION",
                                                            "AWS_DEFAULT_REGION", "AZURE_STORAGE_CONNECTION_STRING",
                                                            "AZURE_STORAGE_ACCOUNT_NAME"))}


def _sources():
    import ast

    for folder in ("pipeline", "train"):
        for f in sorted((ROOT / folder).rglob("*.py")):
            yield f.relative_to(ROOT).as_posix(), ast.parse(f.read_text())


def test_every_join_of_a_name_read_from_data_goes_through_join_under():
    import ast

    found = []
    for rel, tree in _sources():
        for node in ast.walk(tree):
            if isinstance(node, ast.BinOp) and isinstance(node.op, ast.Div):
                left, right = ast.unparse(node.left), node.right
                data = isinstance(right, ast.Subscript) or (
                    isinstance(right, ast.Call) and isinstance(right.func, ast.Attribute)
                    and right.func.attr in ("get", "strip", "lstrip", "rstrip", "pop"))
                if data and any(w in left for w in PATHISH) and (rel, ast.unparse(node)) not in FROM_CODE:
                    found.append(f"{rel}:{node.lineno}: {ast.unparse(node)}")
    assert found == [], "join these with paths.join_under (or say in FROM_CODE why the name is code's): " + \
        "; ".join(found)


def test_the_environment_is_read_through_env_int_or_names_a_root():
    import ast

    found = []
    for rel, tree in _sources():
        if rel == "pipeline/paths.py":
            continue
        for node in ast.walk(tree):
            name = None
            if isinstance(node, ast.Call) and ast.unparse(node.func) in ("os.environ.get", "os.getenv"):
                name = ast.literal_eval(node.args[0]) if isinstance(node.args[0], ast.Constant) else "?"
            elif isinstance(node, ast.Subscript) and ast.unparse(node.value) == "os.environ":
                name = ast.literal_eval(node.slice) if isinstance(node.slice, ast.Constant) else "?"
            if name is not None and (rel, name) not in ENV_ROOTS:
                found.append(f"{rel}:{node.lineno}: {name}")
    assert found == [], "read these with paths.env_int (or name the root in ENV_ROOTS): " + "; ".join(found)

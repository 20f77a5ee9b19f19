"""The leaf modules every command shares: flags from a config dataclass and back (cliargs), atomic directory
replacement (files), and the import layering that keeps them leaves and the commands free of circles."""

import argparse
import ast
import json
from dataclasses import dataclass, field
from pathlib import Path

import pytest

from edgevr.cliargs import ModelArgs, add_fields, add_model_args, arg, from_args, parse_size, read_config, size_type
from edgevr.errors import EdgevrError
from edgevr.files import atomic_dir, replace_dir

ROOT = Path(__file__).resolve().parents[1]


@dataclass
class Demo:
    name: str = field(default="x", metadata=arg("what it is"))
    count: int = 2
    rate: float | None = None
    mode: str = field(default="a", metadata=arg(choices=("a", "b")))
    size: tuple[int, int] | None = field(default=None, metadata=arg(type=size_type))
    fast: bool = False
    progress: bool = True
    hidden: str = field(default="h", metadata=arg(cli=False))


def parser(**kw) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser()
    add_fields(p, Demo, **kw)
    return p


def test_fields_become_flags_and_the_dataclass_comes_back():
    args = parser().parse_args(["--name", "y", "--count", "5", "--rate", "0.5", "--mode", "b", "--size", "64x36",
                                "--fast", "--no-progress"])
    assert from_args(Demo, args) == Demo("y", 5, 0.5, "b", (64, 36), True, False)
    assert from_args(Demo, parser().parse_args([])) == Demo()
    assert "--hidden" not in parser().format_help()


def test_bad_values_are_usage_errors(capsys):
    for argv in (["--mode", "c"], ["--size", "big"], ["--count", "two"]):
        with pytest.raises(SystemExit) as e:
            parser().parse_args(argv)
        assert e.value.code == 2
    assert "expected WIDTHxHEIGHT, got 'big'" in capsys.readouterr().err


def test_sparse_flags_layer_over_a_config_file_over_the_defaults(tmp_path):
    p = parser(sparse=True)
    assert all(v is None for v in vars(p.parse_args([])).values())
    (tmp_path / "c.json").write_text(json.dumps({"_comment": "ignored", "count": 7, "name": "from-file"}))
    base = read_config(str(tmp_path / "c.json"), Demo)
    assert from_args(Demo, p.parse_args(["--name", "flag", "--no-progress"]), base) == \
        Demo(name="flag", count=7, progress=False)
    (tmp_path / "bad.json").write_text(json.dumps({"nope": 1}))
    with pytest.raises(EdgevrError, match="unknown keys nope"):
        read_config(str(tmp_path / "bad.json"), Demo)


def test_only_exclude_and_overrides():
    p = parser(only=("name", "fast"))
    assert {a.dest for a in p._actions} == {"help", "name", "fast"}
    assert from_args(Demo, parser(exclude=("count",)).parse_args([]), count=9).count == 9


def test_a_field_type_without_a_parser_is_refused():
    @dataclass
    class Odd:
        pair: tuple[int, int] = (1, 2)

    with pytest.raises(TypeError, match="arg\\(type=...\\)"):
        add_fields(argparse.ArgumentParser(), Odd)


def test_model_args_are_the_fields_of_model_args():
    p = argparse.ArgumentParser()
    add_model_args(p)
    assert from_args(ModelArgs, p.parse_args(["--order", "prompt_first", "--seed", "3"])) == \
        ModelArgs(order="prompt_first", seed=3)


def test_parse_size():
    assert parse_size("640x360") == (640, 360) and parse_size("32X24") == (32, 24)
    with pytest.raises(EdgevrError, match="WIDTHxHEIGHT"):
        parse_size("640")


def test_atomic_dir_replaces_the_target_or_leaves_it_alone(tmp_path):
    out = tmp_path / "out"
    with atomic_dir(out) as tmp:
        (tmp / "a.txt").write_text("one")
    assert (out / "a.txt").read_text() == "one"
    with pytest.raises(RuntimeError):
        with atomic_dir(out) as tmp:
            (tmp / "a.txt").write_text("half")
            raise RuntimeError
    assert (out / "a.txt").read_text() == "one" and sorted(p.name for p in tmp_path.iterdir()) == ["out"]
    (tmp_path / "new").mkdir()
    (tmp_path / "new" / "b.txt").write_text("two")
    replace_dir(tmp_path / "new", out, durable=True)
    assert [p.name for p in out.iterdir()] == ["b.txt"] and not (tmp_path / "new").exists()


def _edgevr_imports(path: Path) -> set[str]:
    """Every edgevr module a source file imports, at the top or inside functions."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("edgevr"):
            found.add(node.module)
        elif isinstance(node, ast.Import):
            found.update(a.name for a in node.names if a.name.startswith("edgevr"))
    return found


def _package_imports(package: str) -> set[str]:
    return set().union(*(_edgevr_imports(p) for p in (ROOT / "edgevr" / package).glob("*.py")))


def _module_graph() -> dict[str, set[str]]:
    """edgevr module -> the edgevr modules it imports (top level and inside functions; `from pkg import mod` counts
    as importing pkg.mod)."""
    files = {".".join(p.relative_to(ROOT).with_suffix("").parts).removesuffix(".__init__"): p
             for p in (ROOT / "edgevr").rglob("*.py")}
    graph = {}
    for mod, path in files.items():
        deps = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("edgevr"):
                deps |= {f"{node.module}.{a.name}" if f"{node.module}.{a.name}" in files else node.module
                         for a in node.names}
            elif isinstance(node, ast.Import):
                deps |= {a.name for a in node.names if a.name.startswith("edgevr")}
        graph[mod] = {d for d in deps if d in files and d != mod}
    return graph


def test_the_import_graph_has_no_circle():
    graph, state = _module_graph(), {}

    def visit(m, path):
        state[m] = "open"
        for d in sorted(graph[m]):
            assert state.get(d) != "open", f"import circle: {' -> '.join(path + [d])}"
            if d not in state:
                visit(d, path + [d])
        state[m] = "done"

    for m in sorted(graph):
        if m not in state:
            visit(m, [m])


def test_leaf_modules_and_no_import_circles():
    assert _edgevr_imports(ROOT / "edgevr" / "cliargs.py") <= {"edgevr.errors", "edgevr.constants"}
    assert _edgevr_imports(ROOT / "edgevr" / "constants.py") <= {"edgevr.sequence"}
    assert _edgevr_imports(ROOT / "edgevr" / "files.py") <= {"edgevr.errors"}
    assert _edgevr_imports(ROOT / "edgevr" / "report.py") <= {"edgevr.errors", "edgevr.constants", "edgevr.cliargs"}
    assert not {m for m in _package_imports("eval") if m.split(".")[1] in ("ablate", "report", "cli", "train")}
    assert not {m for m in _package_imports("train") if m.split(".")[1] in ("eval", "ablate", "report", "cli")}

"""The structural gates of issue 23: what may not creep back in."""

import importlib.util
import pathlib

ROOT = pathlib.Path(__file__).resolve().parents[1]


def _counter():
    spec = importlib.util.spec_from_file_location("count_private_imports", ROOT / "tools" / "count_private_imports.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module




def test_metrics_import_no_private_name_across_modules():
    found = _counter().private_imports(str(ROOT / "olv2bench"), ["metrics"])
    assert found == [], found


def test_the_package_imports_no_private_name_across_modules():
    found = _counter().private_imports(str(ROOT / "olv2bench"))
    assert found == [], found


def _imported_modules(path: pathlib.Path) -> set:
    """The modules a file imports, resolved to dotted names inside olv2bench (``olv2bench.result``)."""
    import ast

    package = ".".join(path.relative_to(ROOT).parts[:-1])  # the package a relative import starts from
    out = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            out.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = package.split(".")[: len(package.split(".")) - node.level + 1] if node.level else []
            module = ".".join(base + ([node.module] if node.module else []))
            out.add(module)
            out.update(f"{module}.{alias.name}" for alias in node.names)
    return out


def test_io_never_imports_the_result():
    """io/ turns files into frames and back; the result is above it (the layering of docs/architecture.md)."""
    offenders = {str(p.relative_to(ROOT)) for p in (ROOT / "olv2bench" / "io").rglob("*.py")
                 if any(m == "olv2bench.result" or m.startswith("olv2bench.result.") for m in _imported_modules(p))}
    assert offenders == set(), offenders


def test_the_import_resolver_sees_a_result_import():
    here = ROOT / "olv2bench" / "io" / "parquet_io.py"
    assert "olv2bench.jsonable" in _imported_modules(here)  # ``from ..jsonable import to_jsonable``
    assert "olv2bench.result" in _imported_modules(ROOT / "olv2bench" / "cli" / "main.py")  # a lazy import, too


def test_the_counter_sees_a_private_import(tmp_path):
    pkg = tmp_path / "metrics"
    pkg.mkdir()
    (pkg / "a.py").write_text("from .b import _hidden, shown\nfrom olv2bench.x import _also\nfrom numpy import _np\n")
    found = _counter().private_imports(str(tmp_path), ["metrics"])
    assert [(f.path, f.name) for f in found] == [("metrics/a.py", "_hidden"), ("metrics/a.py", "_also")]


def test_all_is_the_public_namespace():
    import types
    import warnings

    import olv2bench

    public = {n for n in dir(olv2bench) if not n.startswith("_")
              and not isinstance(getattr(olv2bench, n), types.ModuleType)}  # subpackages (olv2bench.io) aside
    assert public == set(olv2bench.__all__) - {"__version__"}
    assert not {"Any", "Callable", "functools", "warnings"} & set(dir(olv2bench))
    star: dict = {}
    exec("from olv2bench import *", star)
    assert set(olv2bench.__all__) <= set(star)
    for old in ("load_ground_truth", "load_predictions"):  # deprecated: importable, not public
        assert old not in olv2bench.__all__ and old not in dir(olv2bench)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            getattr(olv2bench, old)
        assert callable(getattr(olv2bench, old)) and not caught  # the warning comes with the call (test_api)


def test_cli_protocol_choices_are_the_protocol_enum():
    import argparse
    import importlib

    from olv2bench.config import EvalConfig
    from olv2bench.constants import DEFAULT_PROTOCOL, PROTOCOL_NAMES, Protocol

    assert PROTOCOL_NAMES == tuple(p.value for p in Protocol) and EvalConfig().protocol is DEFAULT_PROTOCOL
    cli_main = importlib.import_module("olv2bench.cli.main")  # the module (olv2bench.cli.main is its function)
    seen = {}
    for command in ("score", "plot", "report", "trend"):
        sub = next(a for a in cli_main._parser()._actions if isinstance(a, argparse._SubParsersAction))
        option = next(a for a in sub.choices[command]._actions if "--protocol" in a.option_strings)
        seen[command] = (tuple(option.choices), option.default)
    both = PROTOCOL_NAMES + ("both",)
    assert seen == {"score": (both, DEFAULT_PROTOCOL.value), "plot": (PROTOCOL_NAMES, DEFAULT_PROTOCOL.value),
                    "report": (PROTOCOL_NAMES, DEFAULT_PROTOCOL.value), "trend": (both, DEFAULT_PROTOCOL.value)}


def _task_counter():
    spec = importlib.util.spec_from_file_location("count_task_branches", ROOT / "tools" / "count_task_branches.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


#: Files that still name a specific task outside the registry and the tasks' own modules (issue 23): the Task
#: enum and its constants (constants.py), and the kit's two per-task entry points (compat/_calls.py: the kit's
#: own function names, one a task). The evidence's arrays, the leaderboard's store and bootstrap take the task's
#: spec (TaskSpec.evidence_codec, resample, areas).
TASK_NAMING_PENDING = {"compat/_calls.py", "constants.py"}


def test_only_the_registry_names_a_task():
    found = {path for path, _ in _task_counter().task_mentions(str(ROOT / "olv2bench"))}
    assert found <= TASK_NAMING_PENDING, sorted(found - TASK_NAMING_PENDING)


def test_the_task_counter_sees_a_task_branch():
    count = _task_counter().mentions
    assert count('if spec.task is Task.LANESEGMENT:\n    pass\nx = t == "centerline"\ny = is_lanesegment(e)\n') == 3
    assert count('"""centerline"""\nx = f["centerline"]\nk = ("centerline", "left")\n') == 0
    assert _task_counter().is_task_module("frames/lanesegment.py") and _task_counter().is_task_module("tasks/x.py")
    assert not _task_counter().is_task_module("evaluator.py")

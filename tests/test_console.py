"""The console script's early start of the pickle decoder, and a package import that loads nothing heavy."""

from __future__ import annotations

import os
import pickle
import subprocess
import sys
import textwrap

from conftest import ROOT

from olv2bench.console import names_a_pickle, pickles_named

_CASE = ROOT / "fixtures" / "conformance" / "public-edge"


def _python(code: str) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    return subprocess.run([sys.executable, "-c", textwrap.dedent(code)], capture_output=True, text=True, env=env,
                          timeout=120)


def test_import_olv2bench_loads_no_numpy_and_its_names_still_resolve():
    out = _python("""
        import sys
        import olv2bench
        assert "numpy" not in sys.modules, "numpy loaded by the package import"
        assert callable(olv2bench.evaluate) and olv2bench.Protocol("v1.0").value == "v1.0"
        from olv2bench import Evaluator, open_predictions, PredictionWriter  # noqa: F401
        print("ok")
    """)
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr


def test_only_a_regular_file_that_starts_as_a_pickle_counts(tmp_path):
    fifo = tmp_path / "fifo.pkl"
    os.mkfifo(fifo)  # opening it for reading would block: it must never be opened
    (tmp_path / "p.json").write_bytes(b"{}")
    (tmp_path / "empty.pkl").write_bytes(b"")
    assert names_a_pickle([str(_CASE / "pred.pkl")])
    old = tmp_path / "old.pkl"
    old.write_bytes(pickle.dumps({"results": {}}, protocol=0))  # the readers' rule: protocols 0 and 1 too
    assert names_a_pickle([str(old)])
    assert not names_a_pickle([str(fifo), str(tmp_path), str(tmp_path / "p.json"), str(tmp_path / "empty.pkl"),
                               str(tmp_path / "missing.pkl"), "--json", "x" * 5000, "a\0b"])


def test_the_early_zygote_is_the_one_the_decoder_uses_and_only_one_starts():
    out = _python(f"""
        import warnings
        warnings.simplefilter("ignore")
        from olv2bench import zygote
        assert zygote.start_early() and not zygote.start_early()
        early = zygote._EARLY[0][1]
        from olv2bench.io import pickle_worker as pw
        from olv2bench.io.pickle_io import load_predictions
        load_predictions({str(_CASE / "pred.pkl")!r})
        assert pw._ZYGOTE[0].proc is early and zygote.take_early() is None
        print("ok")
    """)
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr


def test_the_console_script_scores_a_pickle_as_main_does():
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    args = ["score", str(_CASE / "pred.pkl"), str(_CASE / "gt.pkl"), "--json", "--no-f-score"]
    console = subprocess.run([sys.executable, "-m", "olv2bench", *args], capture_output=True, text=True, env=env,
                             timeout=120)
    plain = subprocess.run([sys.executable, "-c", "import sys; from olv2bench.cli.main import main; "
                            "sys.exit(main(sys.argv[1:]))", *args], capture_output=True, text=True, env=env,
                           timeout=120)
    assert console.returncode == plain.returncode == 0, console.stderr + plain.stderr
    assert console.stdout == plain.stdout


def test_the_pickles_named_are_listed_in_order(tmp_path):
    a, b = tmp_path / "a.pkl", tmp_path / "b.pkl"
    a.write_bytes(pickle.dumps({}, protocol=4))
    b.write_bytes(pickle.dumps({}, protocol=2))
    (tmp_path / "c.json").write_bytes(b"{}")
    args = ["score", str(b), "--json", str(tmp_path / "c.json"), str(a), str(tmp_path)]
    assert pickles_named(args) == [str(b), str(a)] and pickles_named(args, 1) == [str(b)]

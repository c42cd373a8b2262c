"""`make mutation`'s configuration (tools/mutation.py, pyproject.toml, docs/testing.md) stays
runnable: every core module has existing tests, the per-module config parses, and the
equivalent-mutant table names mutants of the core modules. (mutmut itself is not needed.)"""

from __future__ import annotations

import sys
import tomllib
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tools"))

import mutation  # noqa: E402


def _cfg() -> tuple[str, dict]:
    text = (REPO / "pyproject.toml").read_text()
    return text, tomllib.loads(text)


def test_every_core_module_exists_and_has_existing_fast_tests() -> None:
    _, cfg = _cfg()
    core = cfg["tool"]["mutmut"]["only_mutate"]
    tests = cfg["tool"]["ssp-mutation"]["tests"]
    assert set(core) == set(tests)
    for path in core:
        assert (REPO / path).is_file(), path
        assert tests[path] and all((REPO / t).is_file() for t in tests[path]), path
    for t in cfg["tool"]["mutmut"]["pytest_add_cli_args_test_selection"]:
        assert (REPO / t).is_file(), t
    for path, funcs in cfg["tool"]["ssp-mutation"]["functions"].items():
        assert path in core
        src = (REPO / path).read_text()
        for f in funcs:  # x_<function> or xǁ<Class>ǁ<method>
            parts = f.removeprefix("x").strip("_ǁ").split("ǁ")
            assert f"def {parts[-1]}(" in src, f
            if len(parts) == 2:
                assert f"class {parts[0]}(" in src, f


def test_module_folder_config_mutates_one_module_with_its_tests() -> None:
    text, cfg = _cfg()
    body = mutation.without_mutation_tables(text)
    rest = tomllib.loads(body)
    assert "mutmut" not in rest["tool"] and "ssp-mutation" not in rest["tool"]
    assert rest["project"] == cfg["project"] and rest["tool"]["ruff"] == cfg["tool"]["ruff"]
    mm = mutation.module_config("app/tiling.py", cfg)
    new = tomllib.loads(body + "\n[tool.mutmut]\n"
                        + "\n".join(f"{k} = {mutation._toml_value(v)}" for k, v in mm.items()))
    got = new["tool"]["mutmut"]
    assert got["only_mutate"] == ["app/tiling.py"] and got["mutants_dir"] == "mutants"
    assert got["pytest_add_cli_args_test_selection"] == ["tests/app/test_tiling.py"]
    assert got["use_git_change_detection"] is False
    assert new["tool"]["pytest"] == cfg["tool"]["pytest"]


def test_equivalent_mutants_are_named_after_core_functions_with_a_reason() -> None:
    _, cfg = _cfg()
    eq = mutation.equivalent_mutants(REPO / "docs" / "testing.md")
    assert eq, "docs/testing.md lists no equivalent mutant"
    mods = {mutation.module_name(p) for p in cfg["tool"]["mutmut"]["only_mutate"]}
    for name, reason in eq.items():
        assert name.rsplit(".", 1)[0] in mods, name
        assert len(reason) > 20, name


def _tests_conftest():
    import importlib.util

    spec = importlib.util.spec_from_file_location("tests_conftest_copy",
                                                  REPO / "tests" / "conftest.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_under_mutation_a_mutants_tests_run_fastest_first(tmp_path: Path, monkeypatch) -> None:
    import json
    from types import SimpleNamespace

    conftest = _tests_conftest()
    items = [SimpleNamespace(nodeid=n, path=REPO / n.split("::")[0])
             for n in ("tests/b.py::slow", "tests/app/test_demo.py::t", "tests/a.py::fast")]
    stats = tmp_path / "mutmut-stats.json"
    monkeypatch.setenv("SSP_MUTATION_STATS", str(stats))
    conftest.pytest_collection_modifyitems(items)  # no stats yet (mutmut's stats run)
    assert [i.nodeid for i in items][0] == "tests/app/test_demo.py::t"  # LONG_FILES first
    stats.write_text(json.dumps({"duration_by_test": {"tests/b.py::slow": 2.0,
                                                      "tests/a.py::fast": 0.1,
                                                      "tests/app/test_demo.py::t": 0.5}}))
    conftest.pytest_collection_modifyitems(items)
    assert [i.nodeid for i in items] == ["tests/a.py::fast", "tests/app/test_demo.py::t",
                                         "tests/b.py::slow"]
    # tools/mutation.py names the stats file of the module's folder
    env: dict[str, str] = {}

    def popen(*args: object, **kwargs: dict) -> None:
        env.update(kwargs["env"])
        raise RuntimeError("not started")

    monkeypatch.setattr(mutation, "REPO", tmp_path)
    monkeypatch.setattr(mutation, "WORK", tmp_path / "build")
    monkeypatch.setattr(mutation, "_codes", lambda path: None)
    monkeypatch.setattr(mutation.subprocess, "Popen", popen)
    mutation.workdir("ssp/core/geometry.py").mkdir(parents=True)
    with pytest.raises(RuntimeError, match="not started"):
        mutation.run_module("ssp/core/geometry.py", _cfg()[1], 1, 1.0)
    assert env["SSP_MUTATION_STATS"] == str(tmp_path / "build" / "ssp_core_geometry"
                                            / "mutants" / "mutmut-stats.json")

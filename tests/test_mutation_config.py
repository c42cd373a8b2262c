"""`make mutation`'s configuration (tools/mutation.py, pyproject.toml, docs/testing.md) stays
runnable: every core module has existing tests, the per-module config parses, and the
equivalent-mutant table names mutants of the core modules. (mutmut itself is not needed.)"""

from __future__ import annotations

import sys
import tomllib
from pathlib import Path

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

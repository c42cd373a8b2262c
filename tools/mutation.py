"""`make mutation`: mutmut over the core modules, one module at a time, bounded in time.

    python tools/mutation.py [--modules ssp/core/geometry.py app/tiling.py] [--jobs 2]
                             [--budget-min 28] [--report build/mutation/report.md]

For each module (default: ``only_mutate`` of ``[tool.mutmut]`` in pyproject.toml, smallest
first) it prepares ``build/mutation/<module>/``: the repository's ``ssp/``, ``app/`` and
``tests/`` linked in, and a pyproject.toml whose ``[tool.mutmut]`` is the repository's with only
that module mutated and only its fast tests selected (``[tool.ssp-mutation.tests]``; in
``ssp/models/ssp/network.py`` only the functions of ``[tool.ssp-mutation.functions]``), then runs
``mutmut run`` there on the mutants without a verdict yet. Verdicts are kept in that folder,
so a run stopped at the budget goes on where it stopped the next time (a changed function's
mutants are tried again; ``rm -rf build/mutation`` starts afresh).

The report (default ``build/mutation/report.md``) gives per module the mutants, how many were
tried, killed (a test failed or timed out), survived (no selected test failed, or none reached
the function), judged equivalent (the table in docs/testing.md) and the score

    killed / (tried - equivalent)

then the diff of every surviving mutant not judged equivalent. Not part of ``make test`` or CI
(docs/testing.md).
"""

from __future__ import annotations

import argparse
import fnmatch
import json
import os
import re
import signal
import subprocess
import sys
import time
import tomllib
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
WORK = REPO / "build" / "mutation"
LINKED = ("ssp", "app", "tests")
EQUIVALENT_RE = re.compile(r"^\|\s*`([^`]+__mutmut_\d+)`\s*\|")
KILLED = {"killed", "timeout", "caught by type check"}  # mutmut's verdicts
SURVIVED = {"survived", "no tests"}


def _pyproject() -> tuple[str, dict]:
    text = (REPO / "pyproject.toml").read_text()
    return text, tomllib.loads(text)


def module_name(path: str) -> str:
    return path.removesuffix(".py").replace("/", ".")


def workdir(path: str) -> Path:
    return WORK / module_name(path).replace(".", "_")


def _toml_value(v: object) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    return json.dumps(v)  # strings and numbers: JSON's forms are valid TOML here


def without_mutation_tables(text: str) -> str:
    """pyproject.toml's text without its ``[tool.mutmut]`` and ``[tool.ssp-mutation...]``
    tables (project, pytest and ruff settings stay as they are)."""
    out, skip = [], False
    for line in text.splitlines():
        if line.startswith("["):
            name = line.strip().strip("[]").strip()
            skip = name == "tool.mutmut" or name.startswith("tool.ssp-mutation")
        if not skip:
            out.append(line)
    return "\n".join(out).rstrip() + "\n"


def module_config(path: str, cfg: dict) -> dict:
    """``[tool.mutmut]`` of the module's folder: the repository's, with only ``path`` mutated
    and only its tests selected."""
    mm = dict(cfg["tool"]["mutmut"])
    mm["only_mutate"] = [path]
    mm["mutants_dir"] = "mutants"
    mm["pytest_add_cli_args_test_selection"] = cfg["tool"]["ssp-mutation"]["tests"][path]
    return mm


def prepare(path: str, text: str, cfg: dict) -> Path:
    """``build/mutation/<module>/`` with the sources linked and a one-module mutmut config."""
    d = workdir(path)
    d.mkdir(parents=True, exist_ok=True)
    for name in LINKED:
        link = d / name
        if not link.is_symlink():
            link.symlink_to(REPO / name, target_is_directory=True)
    # the library's default data directory is ../shared of the tree it runs from (the mutants'
    # tree sits in this folder): the repository's ../shared, linked in
    shared = d / "shared"
    if (REPO.parent / "shared").is_dir() and not shared.is_symlink():
        shared.symlink_to(REPO.parent / "shared", target_is_directory=True)
    mm = module_config(path, cfg)
    body = "\n".join(f"{k} = {_toml_value(v)}" for k, v in mm.items())
    new = f"{without_mutation_tables(text)}\n[tool.mutmut]\n{body}\n"
    target = d / "pyproject.toml"
    if not target.exists() or target.read_text() != new:
        target.write_text(new)
    return d


def selected(path: str, codes: dict[str, int | None], cfg: dict) -> dict[str, int | None]:
    funcs = cfg["tool"]["ssp-mutation"].get("functions", {}).get(path)
    if not funcs:
        return codes
    mod = module_name(path)
    pats = [f"{mod}.{f}__mutmut_*" for f in funcs]
    return {k: v for k, v in codes.items() if any(fnmatch.fnmatchcase(k, p) for p in pats)}


def _codes(path: str) -> dict[str, int | None] | None:
    meta = workdir(path) / "mutants" / (path + ".meta")
    if not meta.exists():
        return None
    return json.loads(meta.read_text())["exit_code_by_key"]


def run_module(path: str, cfg: dict, jobs: int, budget_s: float) -> str:
    """``mutmut run`` in the module's folder on its mutants without a verdict; stopped (SIGINT:
    it keeps the verdicts it has) when ``budget_s`` is spent. Returns how it ended."""
    codes = _codes(path)
    if codes is None:  # first run: mutmut generates the mutants
        funcs = cfg["tool"]["ssp-mutation"].get("functions", {}).get(path)
        names = [f"{module_name(path)}.{f}__mutmut_*" for f in funcs] if funcs else []
    else:
        names = [k for k, v in selected(path, codes, cfg).items() if v is None]
        if not names:
            return "nothing left to try"
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "mutmut", "run", "--max-children", str(jobs), *names]
    print(f"+ (cd {workdir(path).relative_to(REPO)} && mutmut run --max-children {jobs} "
          f"[{len(names) or 'all'} mutants])", flush=True)
    log = open(workdir(path) / "mutmut.log", "w")  # noqa: SIM115 - closed below
    proc = subprocess.Popen(cmd, cwd=workdir(path), env=env, stdout=log,
                            stderr=subprocess.STDOUT, start_new_session=True)
    try:
        proc.wait(timeout=max(budget_s, 1.0))
        return "finished" if proc.returncode == 0 else f"mutmut exited {proc.returncode}"
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGINT)
        try:
            proc.wait(timeout=60)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
        return "stopped at the budget"
    finally:
        log.close()


def equivalent_mutants(doc: Path) -> dict[str, str]:
    """``{mutant name: reason}`` from the equivalent-mutant table of docs/testing.md."""
    out: dict[str, str] = {}
    if doc.exists():
        for line in doc.read_text().splitlines():
            m = EQUIVALENT_RE.match(line)
            if m:
                out[m.group(1)] = line.split("|")[2].strip()
    return out


def _diffs(path: str, names: list[str]) -> dict[str, str]:
    """Diffs of mutants, computed by mutmut in the module's folder."""
    if not names:
        return {}
    code = ("import json, sys; from pathlib import Path; "
            "from mutmut.mutation.diff_apply import get_diff_for_mutant as d; "
            "print(json.dumps({n: d(n, path=Path(sys.argv[1])) for n in sys.argv[2:]}))")
    r = subprocess.run([sys.executable, "-c", code, path, *names], cwd=workdir(path),
                       capture_output=True, text=True)
    try:
        return json.loads(r.stdout)
    except json.JSONDecodeError:
        return {n: f"(no diff: {r.stderr.strip()[-200:]})" for n in names}


def report(modules: list[str], cfg: dict, ended: dict[str, str], minutes: float,
           equivalent: dict[str, str]) -> str:
    from mutmut.stats import status_by_exit_code

    rows, survivors = [], []
    for path in modules:
        codes = _codes(path)
        if codes is None:
            rows.append(f"| {path} | - | 0 | - | - | - | - | not yet run |")
            continue
        v = {k: (None if c is None else status_by_exit_code[c])
             for k, c in selected(path, codes, cfg).items()}
        tried = {k: c for k, c in v.items() if c is not None}
        killed = sum(c in KILLED for c in tried.values())
        surv = [k for k, c in tried.items() if c in SURVIVED]
        no_tests = sum(c == "no tests" for c in tried.values())
        other = len(tried) - killed - len(surv)
        eq = [k for k in surv if k in equivalent]
        denom = len(tried) - len(eq) - other
        score = f"{100.0 * killed / denom:.1f} %" if denom > 0 else "-"
        state = ended.get(path, "not run this time")
        rows.append(f"| {path} | {len(v)} | {len(tried)} | {killed} | {len(surv) - len(eq)} "
                    f"({no_tests}) | {len(eq)} | {other} | {score} ({state}) |")
        survivors.append((path, [k for k in surv if k not in equivalent]))
    out = [
        "# Mutation report", "",
        f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, {minutes:.1f} min.", "",
        "score = killed / (tried - equivalent - other). survived (no tests): no selected test "
        "failed (in brackets: none reached the function). other: suspicious, segfault or "
        "skipped verdicts.", "",
        "| module | mutants | tried | killed | survived (no tests) | equivalent | other "
        "| score |",
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: | --- |", *rows, "",
        f"## Surviving mutants ({sum(len(s) for _, s in survivors)}, not judged equivalent)", "",
    ]
    for path, names in survivors:
        diffs = _diffs(path, names)
        for n in names:
            out += [f"### {n}", "", "```diff", diffs.get(n, "").rstrip(), "```", ""]
    return "\n".join(out) + "\n"


def main(argv: list[str] | None = None) -> int:
    text, cfg = _pyproject()
    core = cfg["tool"]["mutmut"]["only_mutate"]
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--modules", nargs="+", default=None,
                   help="module paths (default: all of [tool.mutmut] only_mutate)")
    p.add_argument("--jobs", type=int, default=os.cpu_count() or 2)
    p.add_argument("--budget-min", type=float, default=28.0,
                   help="stop after this many minutes in all (default 28)")
    p.add_argument("--report", type=Path, default=WORK / "report.md")
    p.add_argument("--report-only", action="store_true", help="rewrite the report, run nothing")
    args = p.parse_args(argv)
    modules = args.modules or core
    unknown = [m for m in modules if m not in core]
    if unknown:
        p.error(f"not in [tool.mutmut] only_mutate: {unknown}")
    t0 = time.monotonic()
    deadline = t0 + args.budget_min * 60
    ended: dict[str, str] = {}
    if not args.report_only:
        for path in modules:
            left = deadline - time.monotonic()
            if left < 30:
                ended[path] = "budget spent before it"
                continue
            prepare(path, text, cfg)
            t_mod = time.monotonic()
            ended[path] = (f"{run_module(path, cfg, args.jobs, left)} in "
                           f"{(time.monotonic() - t_mod) / 60:.1f} min")
            print(f"  {path}: {ended[path]}", flush=True)
    os.chdir(REPO)
    text_out = report(modules, cfg, ended, (time.monotonic() - t0) / 60,
                      equivalent_mutants(REPO / "docs" / "testing.md"))
    args.report.parent.mkdir(parents=True, exist_ok=True)
    args.report.write_text(text_out)
    print(text_out.split("## Surviving")[0])
    print(f"report: {args.report}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

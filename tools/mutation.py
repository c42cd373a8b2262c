"""`make mutation`: mutmut over the core modules, bounded in time, with a per-module report.

    python tools/mutation.py [--modules ssp/geometry.py app/tiling.py] [--jobs 2]
                             [--budget-min 28] [--report build/mutation/report.md]

Runs ``mutmut run`` (its settings: ``[tool.mutmut]`` in pyproject.toml) on the mutants of the
chosen modules (default: every module of ``only_mutate``; in ``ssp/network.py`` only the
constant-velocity prior and the heads, :data:`FOCUS`), stops it when the budget is spent (the
mutants tried so far keep their verdicts), and writes the report: per module the mutants tried,
killed (a test failed or the run timed out), survived, not reached by any selected test,
judged equivalent (the table in docs/testing.md) and the score

    killed / (tried - equivalent)

then the diff of every surviving mutant that is not in the equivalent table. Not part of
``make test`` or CI (docs/testing.md). Needs the ``mutation`` extra (``make mutation``
installs it).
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
# Modules where only some functions are mutated (glob patterns of mutmut's function names:
# ``x_<function>`` and ``xǁ<Class>ǁ<method>``).
FOCUS = {
    "ssp/network.py": ["x_cv_prior", "x_at_base_cell", "x_cell_centres", "x_space_to_depth",
                       "xǁSSPNetǁforward"],
}
EQUIVALENT_RE = re.compile(r"^\|\s*`([^`]+__mutmut_\d+)`\s*\|")
KILLED = {"killed", "timeout", "caught by type check"}  # mutmut's verdicts
SURVIVED = {"survived", "no tests"}


def _config() -> dict:
    return tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["mutmut"]


def module_name(path: str) -> str:
    return path.removesuffix(".py").replace("/", ".")


def patterns_for(path: str) -> list[str]:
    """mutmut mutant-name globs of a module's mutants to run."""
    mod = module_name(path)
    if path in FOCUS:
        return [f"{mod}.{f}__mutmut_*" for f in FOCUS[path]]
    return [f"{mod}.*"]


def equivalent_mutants(doc: Path) -> dict[str, str]:
    """``{mutant name: reason}`` from the equivalent-mutant table of docs/testing.md."""
    out: dict[str, str] = {}
    if not doc.exists():
        return out
    for line in doc.read_text().splitlines():
        m = EQUIVALENT_RE.match(line)
        if m:
            out[m.group(1)] = line.split("|")[2].strip()
    return out


def run_mutmut(patterns: list[str], jobs: int, budget_s: float) -> bool:
    """``mutmut run`` on ``patterns``; stops it (SIGINT: it saves what it has) at the budget.
    Returns True when it finished by itself."""
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "mutmut", "run", "--max-children", str(jobs), *patterns]
    print("+", " ".join(cmd), flush=True)
    proc = subprocess.Popen(cmd, cwd=REPO, env=env, start_new_session=True)
    try:
        proc.wait(timeout=budget_s)
        return proc.returncode == 0
    except subprocess.TimeoutExpired:
        print(f"budget of {budget_s / 60:.0f} min spent: stopping mutmut", flush=True)
        os.killpg(proc.pid, signal.SIGINT)
        try:
            proc.wait(timeout=60)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
        return False


def verdicts(mutants_dir: Path, path: str) -> dict[str, str | None]:
    """``{mutant name: mutmut's verdict, None if not tried}`` of a module's selected mutants."""
    from mutmut.stats import status_by_exit_code  # reads [tool.mutmut] from the cwd

    meta = mutants_dir / (path + ".meta")
    if not meta.exists():
        return {}
    pats = patterns_for(path)
    codes = json.loads(meta.read_text())["exit_code_by_key"]
    return {k: (None if c is None else status_by_exit_code[c]) for k, c in codes.items()
            if any(fnmatch.fnmatchcase(k, p) for p in pats)}


def survivor_diff(name: str, path: str) -> str:
    try:
        from mutmut.mutation.diff_apply import get_diff_for_mutant

        return get_diff_for_mutant(name, path=Path(path))
    except Exception as e:  # the report still lists the name
        return f"(no diff: {e})"


def report(modules: list[str], mutants_dir: Path, finished: bool, minutes: float,
           equivalent: dict[str, str]) -> str:
    rows, survivors = [], []
    for path in modules:
        v = verdicts(mutants_dir, path)
        tried = {k: c for k, c in v.items() if c is not None}
        killed = sum(c in KILLED for c in tried.values())
        surv = [k for k, c in tried.items() if c in SURVIVED]
        no_tests = sum(c == "no tests" for c in tried.values())
        other = len(tried) - killed - len(surv)
        eq = [k for k in surv if k in equivalent]
        denom = len(tried) - len(eq) - other
        score = f"{100.0 * killed / denom:.1f} %" if denom > 0 else "-"
        rows.append(f"| {path} | {len(v)} | {len(tried)} | {killed} | {len(surv) - len(eq)} "
                    f"| {no_tests} | {len(eq)} | {other} | {score} |")
        survivors += [(k, path) for k in surv if k not in equivalent]
    out = [
        "# Mutation report", "",
        f"mutmut run {'finished' if finished else 'stopped at the budget'} after "
        f"{minutes:.1f} min ({time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}).", "",
        "score = killed / (tried - equivalent - other); survived counts the mutants no selected "
        "test reached (no tests) too; other = suspicious / segfault / skipped verdicts.", "",
        "| module | mutants | tried | killed | survived | of them no tests | equivalent "
        "| other | score |",
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |", *rows, "",
        f"## Surviving mutants ({len(survivors)}, not judged equivalent)", "",
    ]
    for name, path in survivors:
        out += [f"### {name}", "", "```diff", survivor_diff(name, path).rstrip(), "```", ""]
    return "\n".join(out) + "\n"


def main(argv: list[str] | None = None) -> int:
    cfg = _config()
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--modules", nargs="+", default=cfg["only_mutate"],
                   help="module paths (default: only_mutate of [tool.mutmut])")
    p.add_argument("--jobs", type=int, default=os.cpu_count() or 2)
    p.add_argument("--budget-min", type=float, default=28.0,
                   help="stop mutmut after this many minutes (default 28)")
    p.add_argument("--report", type=Path, default=REPO / "build" / "mutation" / "report.md")
    p.add_argument("--report-only", action="store_true", help="rewrite the report, run nothing")
    args = p.parse_args(argv)
    unknown = [m for m in args.modules if m not in cfg["only_mutate"]]
    if unknown:
        p.error(f"not in [tool.mutmut] only_mutate: {unknown}")
    mutants_dir = REPO / cfg.get("mutants_dir", "mutants")
    t0 = time.monotonic()
    finished = True
    if not args.report_only:
        patterns = [pat for m in args.modules for pat in patterns_for(m)]
        finished = run_mutmut(patterns, args.jobs, args.budget_min * 60)
    os.chdir(REPO)
    text = report(args.modules, mutants_dir, finished, (time.monotonic() - t0) / 60,
                  equivalent_mutants(REPO / "docs" / "testing.md"))
    args.report.parent.mkdir(parents=True, exist_ok=True)
    args.report.write_text(text)
    print(text.split("## Surviving")[0])
    print(f"report: {args.report}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Rewrite the example answers of README.md and docs/ from the shipped models.

    python tools/doc_answers.py           # rewrite every answer block in place
    python tools/doc_answers.py --check   # only say which ones differ (exit 1 if any)

An answer block is a ```json block right after a block marked ``<!-- doc-test: server -->``
(or ``<!-- doc-test: refused -->``, an example of an error answer) that runs ``curl``. This
starts the service on the repository's ``model_store`` (the default model ``ssp-all``, as
``make serve``) on a free port, runs each such command twice (the second answer is printed: its
timings are not the first request's) and writes the answer in the docs' layout
(:func:`format_answer`): one line per agent, positions and ``confidence`` as the service sends
them, ``covariance`` to :data:`COV_DIGITS` significant digits (the service sends float32, e.g.
``0.009421824``).

``tests/test_docs_commands.py`` runs the same commands against a real server and compares
every number of each printed answer with the served one (:func:`compare`) to its printed
precision, ``timing_ms`` excepted (milliseconds of this machine at that moment).
"""

from __future__ import annotations

import argparse
import json
import re
import socket
import subprocess
import sys
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from app.pipeline import ANSWER_DECIMALS  # noqa: E402

DOCS = [REPO / "README.md", *sorted((REPO / "docs").glob("*.md"))]
COV_DIGITS = 4
NOT_COMPARED = frozenset({"timing_ms"})
# the keys whose numbers the service rounds to ANSWER_DECIMALS decimals
ROUNDED_KEYS = frozenset({"positions", "confidence"})
# a block run against the service that must answer (server) or must be refused (refused)
MARKS = ("<!-- doc-test: server -->", "<!-- doc-test: refused -->")
_TAG = "\u00a7"  # wraps a number pre-formatted as text inside json.dumps


@dataclass
class AnswerBlock:
    doc: Path
    command: str  # the marked block's text
    start: int  # 0-based line of the ```json fence
    end: int  # 0-based line of its closing fence


def answer_blocks(doc: Path) -> list[AnswerBlock]:
    """The marked ``curl`` blocks of ``doc`` followed by a ```json block."""
    lines = doc.read_text().splitlines()
    out, i = [], 0
    while i < len(lines):
        if lines[i].strip() not in MARKS or not lines[i + 1].startswith("```"):
            i += 1
            continue
        j = i + 2
        while not lines[j].startswith("```"):
            j += 1
        command = "\n".join(lines[i + 2:j])
        k = j + 1
        while k < len(lines) and not lines[k].strip():
            k += 1
        if "curl" in command and k < len(lines) and lines[k].strip() == "```json":
            e = k + 1
            while not lines[e].startswith("```"):
                e += 1
            out.append(AnswerBlock(doc, command, k, e))
            i = e
        i += 1
    return out


def _cov(v: float) -> str:
    return _TAG + f"{v:#.{COV_DIGITS}g}" + _TAG


def _dumps(obj: Any) -> str:
    text = json.dumps(obj, ensure_ascii=False)
    return text.replace('"' + _TAG, "").replace(_TAG + '"', "")


def _agent_line(a: dict[str, Any]) -> str:
    a = dict(a)
    if a.get("covariance") is not None:
        a["covariance"] = [[_cov(v) for v in row] for row in a["covariance"]]
    return _dumps(a)


def _rest(d: dict[str, Any], skip: tuple[str, ...]) -> str:
    """``d``'s other keys as JSON, without the braces."""
    return _dumps({k: v for k, v in d.items() if k not in skip})[1:-1]


def format_answer(ans: dict[str, Any]) -> str:
    """A ``POST /predict`` answer in the docs' layout (one line per agent); an error answer as
    the service sends it (compact, one line)."""
    if "scenes" not in ans:
        return json.dumps(ans, ensure_ascii=False, separators=(",", ":"))
    lines = ["{", f'  "model": {_dumps(ans["model"])},']
    opened = '  "scenes": ['
    for k, s in enumerate(ans["scenes"]):
        lines.append(f'{opened}{{"scene_id": {_dumps(s["scene_id"])}, "agents": [')
        agents = [_agent_line(a) for a in s["agents"]]
        lines += [f"    {a}," for a in agents[:-1]] + [f"    {agents[-1]}"]
        close = "]," if k == len(ans["scenes"]) - 1 else ","
        lines.append(f'  ], {_rest(s, ("scene_id", "agents"))}}}{close}')
        opened = "  "
    lines += [f'  {_rest(ans, ("model", "scenes"))}', "}"]
    return "\n".join(lines)


class Printed(float):
    """A number of a printed answer, with the text it was printed as."""

    text: str

    def __new__(cls, text: str) -> Printed:
        obj = super().__new__(cls, float(text))
        obj.text = text
        return obj

    def unit(self) -> float:
        """One unit of the last printed digit (``0.02841``: 1e-5; ``-5.514e-05``: 1e-8); 0 for
        an integer (compared exactly)."""
        if not re.search(r"[.eE]", self.text):
            return 0.0
        mant, _, exp = self.text.lower().partition("e")
        decimals = len(mant.partition(".")[2])
        return 10.0 ** (int(exp or 0) - decimals)


def parse_printed(text: str) -> Any:
    return json.loads(text, parse_float=Printed, parse_int=Printed)


def compare(printed: Any, served: Any, where: str = "", key: str = "") -> list[str]:
    """Where the served answer differs from the printed one: every key, string and number
    (numbers within one unit of their last printed digit, or of the service's rounding for
    positions and confidence: float noise between CPUs may move the last digit by one;
    integers exactly), ``timing_ms`` not compared."""
    if isinstance(printed, dict):
        if not isinstance(served, dict) or set(printed) != set(served):
            return [f"{where}: keys {sorted(printed)} printed, "
                    f"{sorted(served) if isinstance(served, dict) else served!r} served"]
        return [p for k in printed if k not in NOT_COMPARED
                for p in compare(printed[k], served[k], f"{where}.{k}", k)]
    if isinstance(printed, list):
        if not isinstance(served, list) or len(printed) != len(served):
            return [f"{where}: {len(printed)} items printed, {served!r:.80} served"]
        return [p for i, (a, b) in enumerate(zip(printed, served, strict=True))
                for p in compare(a, b, f"{where}[{i}]", key)]
    if isinstance(printed, Printed):
        unit = 10.0 ** -ANSWER_DECIMALS if key in ROUNDED_KEYS else printed.unit()
        ok = isinstance(served, int | float) and not isinstance(served, bool) and \
            abs(float(served) - printed) <= unit * (1 + 1e-6)
        return [] if ok else [f"{where}: {printed.text} printed, {served!r} served"]
    return [] if printed == served else [f"{where}: {printed!r} printed, {served!r} served"]


@contextmanager
def served(store: Path) -> Iterator[int]:
    """The service on ``store`` (default model only) on a free port, in this process."""
    import uvicorn

    from app.main import create_app
    from app.settings import Settings
    from ssp_client import SSPClient

    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    settings = Settings(model_store=store, load_models="ssp-all", background_load=False)
    srv = uvicorn.Server(uvicorn.Config(create_app(settings), host="127.0.0.1", port=port,
                                        log_level="warning"))
    t = threading.Thread(target=srv.run, kwargs={"sockets": [sock]}, daemon=True)
    t.start()
    try:
        SSPClient(f"http://127.0.0.1:{port}").wait_ready(120)
        yield port
    finally:
        srv.should_exit = True
        t.join(10)
        sock.close()


def run_command(command: str, port: int) -> dict[str, Any]:
    """The answer of a docs ``curl`` command, run by bash against ``port``."""
    text = re.sub(r"(localhost|127\.0\.0\.1):8000", rf"\g<1>:{port}", command)
    r = subprocess.run(["bash", "-c", "set -eo pipefail\n" + text], capture_output=True,
                       text=True, timeout=120, check=True)
    return json.loads(r.stdout)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--check", action="store_true", help="only report stale answers")
    args = p.parse_args(argv)
    stale = 0
    with served(REPO / "model_store") as port:
        for doc in DOCS:
            lines = doc.read_text().splitlines()
            for b in reversed(answer_blocks(doc)):  # from the end: line numbers stay valid
                run_command(b.command, port)  # the first request after start-up
                answer = run_command(b.command, port)
                where = f"{doc.relative_to(REPO)}:{b.start + 1}"
                problems = compare(parse_printed("\n".join(lines[b.start + 1:b.end])), answer)
                if problems:
                    stale += 1
                    print(f"{where}: {len(problems)} numbers differ, e.g. {problems[0]}")
                lines[b.start + 1:b.end] = format_answer(answer).splitlines()
            if not args.check:
                doc.write_text("\n".join(lines) + "\n")
    return 1 if args.check and stale else 0


if __name__ == "__main__":
    sys.exit(main())

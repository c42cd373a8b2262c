"""The commands of README.md, docs/ and loadtest/README.md stay true.

Every shell block (```sh / ```bash) is checked statically: each command is `make TARGET` with a
target of the Makefile, `ssp SUBCOMMAND` with options that subcommand has, `python FILE` /
`scripts/*.sh` with a file of the repository, or another known program; nothing calls
`.venv/bin/...` (the convention is the README's set-up, `source .venv/bin/activate`); a path
under `runs/` (which a clone does not have) comes with the training command that makes it.
Inline `ssp ...` and `python FILE` commands in the prose are checked the same way.

Blocks marked `<!-- doc-test -->` on the line before the fence are run as printed, in
document order, in a copy of the clone (links to the repository, with a model store of its own,
so what they write stays there), after the set-up; blocks marked `<!-- doc-test: server -->`
run against a service started from that copy (the real default model), with its port in place
of 8000; blocks marked `<!-- doc-test: refused -->` likewise, and their `curl` must answer an
error (an example of one). A `curl` block of a `server` block must not answer an error
(`"detail"`), and where a ```json block follows
it, every key, string and number of the printed answer must be the served one, each number to
its printed precision, `timing_ms` excepted (`tools/doc_answers.py`, which rewrites those
blocks: `python tools/doc_answers.py`).
"""

from __future__ import annotations

import argparse
import json
import re
import shlex
import socket
import subprocess
import sys
import threading
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

from ssp.data.ethucy import data_dir
from tools.doc_answers import compare, parse_printed

REPO = Path(__file__).resolve().parents[1]
DOCS = [REPO / "README.md", *sorted((REPO / "docs").glob("*.md")), REPO / "loadtest" / "README.md"]
SHELLS = {"sh", "bash", "shell"}
PROGRAMS = {"make", "curl", "ssp", "python", "pytest", "locust", "source", "docker", "ruff", "cd",
            "export", "git", "for", "do", "done"}
FENCE = re.compile(r"^```(\w*)\s*$")
MARK = re.compile(r"^<!--\s*doc-test(?::\s*(\w+))?\s*-->\s*$")
SERVED = ("server", "refused")  # the marks whose blocks run against the service


@dataclass
class Block:
    doc: Path
    line: int  # 1-based line of the opening fence
    lang: str
    text: str
    mark: str | None  # None (not run), "plain" or "server"

    def where(self) -> str:
        return f"{self.doc.relative_to(REPO)}:{self.line}"


def blocks(doc: Path) -> list[Block]:
    out: list[Block] = []
    lines = doc.read_text().splitlines()
    i = 0
    while i < len(lines):
        m = FENCE.match(lines[i])
        if not m:
            i += 1
            continue
        j = i + 1
        while not lines[j].startswith("```"):
            j += 1
        prev = next((x for x in reversed(lines[:i]) if x.strip()), "")
        mm = MARK.match(prev)
        mark = (mm.group(1) or "plain") if mm else None
        out.append(Block(doc, i + 1, m.group(1), "\n".join(lines[i + 1:j]), mark))
        i = j + 1
    return out


ALL_BLOCKS = [b for d in DOCS for b in blocks(d)]
SHELL_BLOCKS = [b for b in ALL_BLOCKS if b.lang in SHELLS]


def _logical_lines(text: str) -> list[str]:
    """``text`` cut at newlines outside quotes, without shell comments (a ``#`` that starts a
    word outside quotes) and with ``\\``-continued lines joined."""
    lines, cur, quote, i = [], [], "", 0
    text = re.sub(r"\\\n", " ", text)
    while i < len(text):
        c = text[i]
        if quote:
            quote = "" if c == quote else quote
        elif c in "'\"":
            quote = c
        elif c == "#" and (i == 0 or text[i - 1] in " \t\n"):
            while i < len(text) and text[i] != "\n":
                i += 1
            continue
        elif c == "\n":
            lines.append("".join(cur))
            cur = []
            i += 1
            continue
        cur.append(c)
        i += 1
    lines.append("".join(cur))
    return [ln for ln in lines if ln.strip()]


def commands(text: str) -> list[list[str]]:
    """The commands of a shell block, as words: split at newlines (outside quotes), `;`,
    `&&`, `||`, `|`; comments and ``VAR=value`` prefixes dropped."""
    out: list[list[str]] = []
    for line in _logical_lines(text):
        lex = shlex.shlex(line, posix=True, punctuation_chars=";&|")
        lex.whitespace_split = True
        lex.commenters = ""
        cur: list[str] = []
        for tok in lex:
            if tok in (";", "&&", "||", "|", "&"):
                out.append(cur)
                cur = []
            else:
                cur.append(tok)
        out.append(cur)
    return [_strip_env(c) for c in out if c]


def _strip_env(words: list[str]) -> list[str]:
    while words and re.match(r"^[A-Z_][A-Z0-9_]*=", words[0]):  # VAR=value prefixes
        words = words[1:]
    return words


def _words(cmd: str) -> list[str]:
    """One command of the prose (inline code), as words."""
    try:
        return _strip_env(shlex.split(cmd))
    except ValueError:
        return _strip_env(cmd.split())


def _make_targets() -> set[str]:
    return set(re.findall(r"^([a-z][a-z0-9_-]*):", (REPO / "Makefile").read_text(), re.M))


def _ssp_options(sub: str) -> set[str] | None:
    from ssp.cli import build_parser

    parser = build_parser([sub])
    action = next(a for a in parser._actions if a.dest == "command")
    p = action.choices.get(sub)
    if p is None:
        return None
    opts = {o for a in p._actions for o in a.option_strings}
    for a in p._actions:  # nested subcommands (ssp scene build)
        if isinstance(a, argparse._SubParsersAction):
            for sp in a.choices.values():
                opts |= {o for b in sp._actions for o in b.option_strings}
    return opts | {"-v", "-q", "--verbose", "--quiet"}


def check_command(words: list[str]) -> str | None:
    """Why a command would not run as printed (None if it would)."""
    if not words:
        return None
    prog = words[0]
    if prog.startswith(".venv/bin/"):
        return "calls .venv/bin/ directly: the convention is the set-up's activation"
    if prog.startswith("scripts/"):
        return None if (REPO / prog).is_file() else f"no such script {prog}"
    if prog not in PROGRAMS:
        return f"unknown program {prog!r}"
    if prog == "make":
        bad = [t for t in words[1:] if "=" not in t and t not in _make_targets()]
        return f"no make target {bad}" if bad else None
    if prog == "python" and len(words) > 1 and words[1] not in ("-m", "-c"):
        return None if (REPO / words[1]).is_file() else f"no such file {words[1]}"
    if prog == "ssp" and len(words) > 1 and not words[1].startswith("-"):
        opts = _ssp_options(words[1])
        if opts is None:
            return f"no ssp subcommand {words[1]!r}"
        bad = [w.split("=")[0] for w in words[2:] if w.startswith("--")
               and w.split("=")[0] not in opts]
        return f"ssp {words[1]} has no option {bad}" if bad else None
    return None


@pytest.mark.parametrize("block", SHELL_BLOCKS, ids=Block.where)
def test_shell_block_commands_exist(block: Block) -> None:
    problems = [f"{' '.join(c)!r}: {why}" for c in commands(block.text)
                if (why := check_command(c))]
    assert not problems, f"{block.where()}: " + "; ".join(problems)


@pytest.mark.parametrize("block", SHELL_BLOCKS, ids=Block.where)
def test_runs_paths_say_how_to_make_them(block: Block) -> None:
    """A path under runs/ must be made in the same block (ssp train / scripts/train_models.sh)
    or its line must say which training makes it."""
    made = False
    for line in re.sub(r"\\\n\s*", " ", block.text).splitlines():
        code = line.split("#")[0]
        if re.search(r"\bssp train\b|train_models\.sh", code):
            made = True
        elif "runs/" in code and not made and "train" not in line.split("#", 1)[-1]:
            pytest.fail(f"{block.where()}: {line.strip()!r} needs a local training run; "
                        "say which (ssp train ... --out runs/..., scripts/train_models.sh)")


INLINE = re.compile(r"`((?:ssp|python) [^`]+)`")


@pytest.mark.parametrize("doc", DOCS, ids=lambda d: str(d.relative_to(REPO)))
def test_inline_commands_exist(doc: Path) -> None:
    text = doc.read_text()
    problems = []
    for cmd in INLINE.findall(text):
        if "{" in cmd or "..." in cmd:  # a synopsis
            continue
        why = check_command(_words(cmd))
        if why:
            problems.append(f"{cmd!r}: {why}")
    assert not problems, f"{doc.relative_to(REPO)}: " + "; ".join(problems)


def test_the_newcomer_path_is_tested() -> None:
    """The README and docs/client.md keep blocks that this test runs (no vacuous pass)."""
    marked = {(b.doc.name, b.mark) for b in ALL_BLOCKS if b.mark}
    assert {("README.md", "plain"), ("README.md", "server"), ("client.md", "plain"),
            ("client.md", "server")} <= marked


def test_the_client_docs_run_predict_v2_and_errors() -> None:
    """docs/client.md's examples that the docs test runs cover POST /predict (Python and
    curl), the Open Inference Protocol with tritonclient, and the errors (a 422, a 413)."""
    run = "\n".join(b.text for b in ALL_BLOCKS if b.doc.name == "client.md"
                    and b.mark == "server")
    for needle in ("client.predict(", "curl -s -X POST localhost:8000/predict",
                   "import tritonclient.http", "client.infer(", "e.status == 422",
                   "e.status == 413"):
        assert needle in run, needle


# -- running the marked blocks ------------------------------------------------------------------

def _link_tree(dst: Path) -> None:
    """A clone's copy: links to the repository's entries, a model store of its own."""
    dst.mkdir()
    for p in REPO.iterdir():
        if p.name not in (".git", ".venv", "runs", "model_store") and not p.name.startswith(
                ".ssp-serve"):
            (dst / p.name).symlink_to(p)
    store = dst / "model_store"
    (store / "scenes").mkdir(parents=True)
    for p in (REPO / "model_store").iterdir():
        if p.name != "scenes":
            (store / p.name).symlink_to(p)
    for p in (REPO / "model_store" / "scenes").iterdir():
        (store / "scenes" / p.name).symlink_to(p)
    (dst / ".venv").symlink_to(Path(sys.prefix))


@pytest.fixture(scope="module")
def clone(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("docs") / "ssp-serve"
    _link_tree(root)
    return root


@pytest.fixture(scope="module")
def server(clone: Path) -> Iterator[tuple[int, int]]:
    """The HTTP and gRPC ports of a service of the clone's store (the blocks' 8000 and 8001)."""
    import uvicorn

    from app.main import create_app
    from app.settings import Settings
    from ssp_client import SSPClient

    # served on a socket bound to port 0 here (no port picked, released and bound again)
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    with socket.socket() as g:
        g.bind(("127.0.0.1", 0))
        grpc_port = g.getsockname()[1]
    settings = Settings(model_store=clone / "model_store", load_models="ssp-all",
                        warmup_passes=1, background_load=False, grpc_port=grpc_port,
                        allow_reload=True)  # the blocks that reload say it needs this
    srv = uvicorn.Server(uvicorn.Config(create_app(settings), host="127.0.0.1", port=port,
                                        log_level="warning"))
    t = threading.Thread(target=srv.run, kwargs={"sockets": [sock]}, daemon=True)
    t.start()
    SSPClient(f"http://127.0.0.1:{port}").wait_ready(60)
    yield port, grpc_port
    srv.should_exit = True
    t.join(10)
    sock.close()


def _run(block: Block, clone: Path, ports: tuple[int, int] | None) -> str:
    text = block.text
    if ports is not None:
        text = re.sub(r"(localhost|127\.0\.0\.1):8000", rf"\g<1>:{ports[0]}", text)
        text = re.sub(r"(localhost|127\.0\.0\.1):8001", rf"\g<1>:{ports[1]}", text)
    env = {"PATH": "/usr/bin:/bin", "HOME": str(clone), "PYTHONPATH": str(REPO),
           "SSP_DATA": str(data_dir()), "OMP_NUM_THREADS": "1"}
    if block.lang == "python":
        script = clone / f"_block_{block.line}.py"
        script.write_text(text)
        cmd = ["bash", "-c", f"source .venv/bin/activate && python {script.name}"]
    else:
        cmd = ["bash", "-c", "set -eo pipefail\nsource .venv/bin/activate\n" + text]
    r = subprocess.run(cmd, cwd=clone, env=env, capture_output=True, text=True, timeout=180)
    assert r.returncode == 0, f"{block.where()} failed ({r.returncode}):\n{r.stdout}\n{r.stderr}"
    if "curl" in text and block.mark == "refused":
        assert '"detail"' in r.stdout, f"{block.where()} was not refused:\n{r.stdout}"
    elif "curl" in text:
        assert '"detail"' not in r.stdout, f"{block.where()} answered an error:\n{r.stdout}"
    return r.stdout


@pytest.mark.parametrize("doc", [d for d in DOCS if any(b.mark for b in blocks(d))],
                         ids=lambda d: str(d.relative_to(REPO)))
def test_marked_blocks_run_as_printed(doc: Path, clone: Path,
                                      request: pytest.FixtureRequest) -> None:
    bs = blocks(doc)
    for k, block in enumerate(bs):
        if block.mark is None:
            continue
        port = request.getfixturevalue("server") if block.mark in SERVED else None
        out = _run(block, clone, port)
        assert out.strip(), f"{block.where()} printed nothing"
        if k + 1 < len(bs) and bs[k + 1].lang == "json" and "curl" in block.text:
            problems = compare(parse_printed(bs[k + 1].text), json.loads(out))
            assert not problems, (f"{bs[k + 1].where()}: the printed answer is stale "
                                  f"(python tools/doc_answers.py rewrites it): "
                                  + "; ".join(problems[:10]))

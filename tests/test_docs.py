"""The documentation's promises: names, signatures, links, commands and code that runs.

- every name in ``gdmvs.__all__`` has a section in docs/api.md, and every
  documented dataclass field exists;
- every signature block in the docs (a ``python`` block that is not valid
  Python, such as ``gdmvs.preset(name: str) -> ModelConfig``) matches the code;
- every other ``python`` block of the docs written with the docs runs, in order,
  one namespace per page (a block right after ``<!-- skip: reason -->`` is
  skipped);
- every ``gdmvs ...`` line of their ``bash`` blocks parses with the real CLI;
- every relative link in docs/*.md and README.md points to an existing file
  (and, with ``#anchor``, to an existing heading).
"""

from __future__ import annotations

import ast
import dataclasses
import importlib
import inspect
import re
import shlex
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

import gdmvs
from gdmvs.cli import build_parser

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
API = DOCS / "api.md"

# The pages written with the examples (issue 4); the others have their own owners.
OWN_PAGES = ["index.md", "quickstart.md", "conventions.md", "api.md", "formats.md", "faq.md"]

_FENCE = re.compile(r"^```(\w*)\n(.*?)^```", re.S | re.M)
_LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)\)")


def blocks(path: Path, lang: str) -> list[tuple[int, str, bool]]:
    """``(line, code, skipped)`` of each fenced block of a language."""
    text = path.read_text(encoding="utf-8")
    out = []
    for m in _FENCE.finditer(text):
        if m.group(1) != lang:
            continue
        before = text[: m.start()].rstrip().splitlines()
        skipped = bool(before) and before[-1].strip().startswith("<!-- skip")
        out.append((text[: m.start()].count("\n") + 1, m.group(2), skipped))
    return out


def is_python(code: str) -> bool:
    try:
        ast.parse(code)
    except SyntaxError:
        return False
    return True


# --------------------------------------------------------------------------- api.md names


def test_every_public_name_has_a_section_in_api_md():
    headings = [line for line in API.read_text().splitlines() if line.startswith("#")]
    missing = [
        name
        for name in gdmvs.__all__
        if not any(re.search(rf"`gdmvs\.{re.escape(name)}[`(]", h) for h in headings)
    ]
    assert not missing, f"docs/api.md has no section for {missing}"


@pytest.mark.parametrize(
    "cls",
    [
        gdmvs.DepthResult,
        gdmvs.ModelConfig,
        gdmvs.StageConfig,
        gdmvs.PatchMatchConfig,
        gdmvs.model.ModelOutput,
    ],
    ids=lambda c: c.__name__,
)
def test_documented_fields_are_the_dataclass_fields(cls):
    text = API.read_text()
    for f in dataclasses.fields(cls):
        assert f"| `{f.name}` |" in text, f"docs/api.md: {cls.__name__}.{f.name} is not documented"


# --------------------------------------------------------------------------- signatures


def _annotation(a: Any) -> str:
    return a if isinstance(a, str) else inspect.formatannotation(a)


def canonical_signature(name: str, obj: Callable[..., Any], drop_self: bool) -> str:
    """``name(p: ann = default, *, ...) -> ret`` as the docs write it, from the code."""
    sig = inspect.signature(obj)
    params = list(sig.parameters.values())
    if drop_self and params and params[0].name == "self":
        params = params[1:]
    parts: list[str] = []
    star = False
    for p in params:
        if p.kind is p.KEYWORD_ONLY and not star:
            parts.append("*")
            star = True
        prefix = {p.VAR_POSITIONAL: "*", p.VAR_KEYWORD: "**"}.get(p.kind, "")
        star = star or p.kind is p.VAR_POSITIONAL
        s = prefix + p.name
        if p.annotation is not p.empty:
            s += f": {_annotation(p.annotation)}"
        if p.default is not p.empty:
            s += f" = {p.default!r}"
        parts.append(s)
    ret = sig.return_annotation
    tail = "" if ret is sig.empty or ret in ("None", None) else f" -> {_annotation(ret)}"
    return f"{name}({', '.join(parts)}){tail}"


def _normalise(sig: str) -> str:
    s = re.sub(r"\s+", "", sig).replace("'", '"')
    return s.replace(",)", ")")


# Names the docs use for methods, and what they stand for.
_ALIASES: dict[str, tuple[Callable[..., Any], bool]] = {
    "predictor": (gdmvs.DepthPredictor.__call__, True),
    "net.forward": (gdmvs.GDPoseMVS.forward, True),
}


def resolve(dotted: str) -> tuple[Callable[..., Any], bool]:
    if dotted in _ALIASES:
        return _ALIASES[dotted]
    parts = dotted.split(".")
    for i in range(len(parts), 0, -1):
        try:
            obj: Any = importlib.import_module(".".join(parts[:i]))
        except ImportError:
            continue
        for attr in parts[i:]:
            obj = getattr(obj, attr)
        return obj, False
    raise LookupError(dotted)


def signature_blocks() -> list[tuple[str, int, str]]:
    out = []
    for page in OWN_PAGES:
        for line, code, _ in blocks(DOCS / page, "python"):
            if not is_python(code):
                out.append((page, line, code.strip()))
    return out


def test_the_docs_have_signature_blocks():
    names = {code.split("(")[0] for _, _, code in signature_blocks()}
    assert {"gdmvs.estimate_depth", "gdmvs.load_model", "predictor"} <= names


@pytest.mark.parametrize(
    "page,line,code", signature_blocks(), ids=lambda x: x.split("(")[0] if "(" in str(x) else x
)
def test_signature_block_matches_the_code(page, line, code):
    m = re.fullmatch(r"([\w.]+)\((.*)\)(\s*->.*)?", code, re.S)
    assert m, f"docs/{page}:{line}: a python block that is neither Python nor a signature"
    name = m.group(1)
    obj, drop_self = resolve(name)
    want = canonical_signature(name, obj, drop_self)
    assert _normalise(code) == _normalise(want), (
        f"docs/{page}:{line}: the documented signature\n{code}\ndiffers from the code's\n{want}"
    )


# --------------------------------------------------------------------------- code that runs


def runnable_blocks(page: str) -> list[tuple[int, str]]:
    found = blocks(DOCS / page, "python")
    return [(line, code) for line, code, skip in found if not skip and is_python(code)]


@pytest.mark.parametrize("page", [p for p in OWN_PAGES if runnable_blocks(p)])
def test_python_blocks_run(page, tmp_path, monkeypatch):
    runnable = runnable_blocks(page)
    monkeypatch.chdir(tmp_path)
    namespace: dict[str, Any] = {"__name__": f"docs_{page}"}
    for line, code in runnable:
        try:
            exec(compile(code, f"docs/{page}:{line}", "exec"), namespace)
        except Exception as e:  # name the block in the failure
            raise AssertionError(f"docs/{page}: the block at line {line} fails: {e!r}") from e


# --------------------------------------------------------------------------- commands


def cli_lines() -> list[tuple[str, int, str]]:
    out = []
    for page in OWN_PAGES:
        for line, code, _ in blocks(DOCS / page, "bash"):
            for k, cmd in enumerate(code.splitlines()):
                cmd = cmd.split(" #")[0].strip()
                if cmd.startswith("torchrun ") and " -m gdmvs " in cmd:
                    cmd = "gdmvs " + cmd.split(" -m gdmvs ", 1)[1]
                if cmd.startswith("gdmvs "):
                    out.append((page, line + 1 + k, cmd))
    return out


def test_the_docs_show_every_subcommand():
    sub = next(a for a in build_parser()._actions if a.dest == "command")
    shown = {cmd.split()[1] for _, _, cmd in cli_lines()}
    assert set(sub.choices) <= shown, f"commands not shown in the docs: {set(sub.choices) - shown}"


@pytest.mark.parametrize("page,line,cmd", cli_lines(), ids=lambda x: str(x))
def test_documented_command_parses(page, line, cmd, capsys):
    try:
        build_parser().parse_args(shlex.split(cmd)[1:])
    except SystemExit:
        err = capsys.readouterr().err.strip().splitlines()
        pytest.fail(f"docs/{page}:{line}: `{cmd}` does not parse: {err[-1] if err else ''}")


# --------------------------------------------------------------------------- links


def slug(heading: str) -> str:
    """GitHub's anchor of a heading."""
    s = heading.strip().lower()
    s = re.sub(r"[^\w\- ]", "", s)
    return s.replace(" ", "-")


def anchors(path: Path) -> set[str]:
    text = _FENCE.sub("", path.read_text(encoding="utf-8"))
    seen: dict[str, int] = {}
    out = set()
    for line in text.splitlines():
        m = re.match(r"#{1,6}\s+(.*)", line)
        if not m:
            continue
        base = slug(m.group(1))
        n = seen.get(base, 0)
        seen[base] = n + 1
        out.add(base if n == 0 else f"{base}-{n}")
    return out


def links() -> list[tuple[Path, str]]:
    out = []
    for page in [*sorted(DOCS.glob("*.md")), ROOT / "README.md"]:
        text = _FENCE.sub("", page.read_text(encoding="utf-8"))
        for m in _LINK.finditer(text):
            target = m.group(1)
            if re.match(r"[a-z]+:", target):  # http:, https:, mailto:
                continue
            out.append((page, target))
    return out


def test_relative_links_point_to_existing_files():
    broken = []
    for page, target in links():
        file, _, anchor = target.partition("#")
        dest = (page.parent / file).resolve() if file else page
        if not dest.exists():
            broken.append(f"{page.relative_to(ROOT)}: {target} (no such file)")
        elif anchor and dest.suffix == ".md" and anchor not in anchors(dest):
            broken.append(f"{page.relative_to(ROOT)}: {target} (no such heading)")
    assert not broken, "broken links:\n" + "\n".join(broken)

"""docs/equations.md against the code: every function it names imports, every test it names exists, every equation
of the paper has a section, and comments elsewhere cite equations by the page's numbers."""

from __future__ import annotations

import ast
import importlib
import os
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "equations.md"

CODE_REF = re.compile(r"`((?:common|services|cli)(?:\.\w+)+)`")  # `common.prior.features.dynamics_features`
TEST_REF = re.compile(r"`(tests/[\w/]+\.py)::(\w+)`")  # `tests/test_x.py::test_name`
LINK = re.compile(r"\]\(([^)#\s]+)(?:#[^)]*)?\)")  # [text](relative/path#anchor)
SECTION = re.compile(r"^## eq\. \((\d+)\)", re.M)
# A citation by LaTeX label or word ("eq. (adp_reward)", "Eq. reward") instead of by number.
LABEL_CITE = re.compile(r"\beqs?\.\s*\(?[A-Za-z_]{2,}", re.I)
NUMBER_CITE = re.compile(r"\beqs?\.\s*\(?(\d+)[a-z]?\)?(?:\s*[-–]\s*\(?(\d+))?", re.I)
DYN_REWARD_CITE = re.compile(r"dynamics[ _]reward[\w\s,(]{0,20}?\beqs?\.\s*\(?(\d+)", re.I)
DYN_REWARD_EQ = 11  # eq. (11) of the paper, eq:dyn_reward


def resolve(dotted: str) -> str | None:
    """None when ``dotted`` is an importable module or an attribute chain below one; else what is missing."""
    parts = dotted.split(".")
    obj: object = None
    for i in range(len(parts), 0, -1):
        name = ".".join(parts[:i])
        try:
            obj = importlib.import_module(name)
        except ModuleNotFoundError as e:
            if e.name is not None and (name == e.name or name.startswith(e.name + ".")):
                continue  # not a module: try the shorter prefix
            raise  # a module that exists failed on a dependency of its own
        break
    else:
        return f"`{dotted}`: no module {parts[0]!r}"
    for j in range(i, len(parts)):
        if not hasattr(obj, parts[j]):
            return f"`{dotted}`: {'.'.join(parts[:j])} has no attribute {parts[j]!r}"
        obj = getattr(obj, parts[j])
    return None


def defined_functions(path: Path) -> set[str]:
    """Function names defined at top level or in a class of a test file."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    names: set[str] = set()
    for node in tree.body:
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            names.add(node.name)
        elif isinstance(node, ast.ClassDef):
            names.update(n.name for n in node.body if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef)))
    return names


def doc_problems(text: str, root: Path, doc_dir: Path) -> list[str]:
    """Every code name that does not resolve, test that does not exist and relative link that leads nowhere."""
    problems = [p for ref in sorted(set(CODE_REF.findall(text))) if (p := resolve(ref)) is not None]
    cache: dict[str, set[str]] = {}
    for file, name in sorted(set(TEST_REF.findall(text))):
        path = root / file
        if not path.is_file():
            problems.append(f"`{file}::{name}`: no file {file}")
            continue
        if name not in cache.setdefault(file, defined_functions(path)):
            problems.append(f"`{file}::{name}`: no function {name} in {file}")
    for target in sorted(set(LINK.findall(text))):
        if "://" not in target and not (doc_dir / target).exists():
            problems.append(f"link ({target}): no such file")
    return problems


def numbered_equations(tex: str) -> int:
    """How many equation numbers a LaTeX source produces: one per ``equation``, one per ``subequations`` block
    (its inner equations are a, b, ...). Other numbered environments and \\nonumber / \\tag raise: extend this."""
    tex = re.sub(r"(?<!\\)%.*", "", tex)  # comments
    if re.search(r"\\(nonumber|notag|tag)\b", tex):
        raise ValueError("\\nonumber / \\tag in the paper: numbered_equations does not handle them")
    n, depth = 0, 0
    for m in re.finditer(r"\\(begin|end)\{(equation|subequations|align|gather|multline|eqnarray|flalign)(\*?)\}", tex):
        kind, env, star = m.groups()
        if env not in ("equation", "subequations"):
            if kind == "begin" and not star:
                raise ValueError(f"{env} in the paper: numbered_equations does not handle it")
            continue
        if env == "subequations":
            depth += 1 if kind == "begin" else -1
            n += kind == "begin"
        elif kind == "begin" and not star and depth == 0:
            n += 1
    return n


def paper_path() -> Path | None:
    env = os.environ.get("ADP_PAPER")
    candidates = [Path(env)] if env else []
    candidates += [ROOT.parent / "shared" / "paper" / "adp.tex", ROOT / "shared" / "paper" / "adp.tex"]
    return next((c for c in candidates if c.is_file()), None)


def sections(text: str) -> dict[int, str]:
    """Body of each '## eq. (N)' section, by N."""
    heads = list(SECTION.finditer(text))
    out: dict[int, str] = {}
    for k, h in enumerate(heads):
        end = heads[k + 1].start() if k + 1 < len(heads) else text.find("\n---", h.end())
        out[int(h.group(1))] = text[h.end() : end if end > 0 else len(text)]
    return out


# ---------------------------------------------------------------------------------------------------------------


def test_every_named_function_test_and_link_exists() -> None:
    text = DOC.read_text(encoding="utf-8")
    assert len(set(CODE_REF.findall(text))) > 40 and len(set(TEST_REF.findall(text))) > 40  # the regexes match
    assert doc_problems(text, ROOT, DOC.parent) == []


def test_the_checker_reports_missing_names() -> None:
    text = (
        "[`common.prior.features.no_such_function`](../common/prior/features.py) "
        "`common.no_such_module.f` `common.prior.features.dynamics_features` "
        "`tests/test_features.py::test_no_such_test` `tests/test_features.py::test_dynamics_features_hand_computed` "
        "`tests/test_nope.py::test_x` [gone](../docs/gone.md)"
    )
    problems = doc_problems(text, ROOT, DOC.parent)
    assert len(problems) == 5, problems
    for missing in ("no_such_function", "no_such_module", "test_no_such_test", "test_nope.py", "gone.md"):
        assert any(missing in p for p in problems), (missing, problems)


def test_every_equation_has_a_section_with_code_and_tests() -> None:
    body = sections(DOC.read_text(encoding="utf-8"))
    assert sorted(body) == list(range(1, len(body) + 1)), sorted(body)
    for n, text in body.items():
        assert CODE_REF.search(text) and TEST_REF.search(text), f"eq. ({n}): no code or no test named"
    paper = paper_path()
    if paper is None:
        pytest.skip("paper source not found (set ADP_PAPER): section count not compared")
    assert numbered_equations(paper.read_text(encoding="utf-8")) == len(body)


def test_numbered_equations_counts_like_latex() -> None:
    tex = r"""
    \begin{equation} a \end{equation}  % \begin{equation} in a comment
    \begin{subequations}\begin{equation} b \end{equation}\begin{equation} c \end{equation}\end{subequations}
    \begin{equation}\begin{aligned} d \\ e \end{aligned}\end{equation}
    \begin{equation*} f \end{equation*}
    """
    assert numbered_equations(tex) == 3  # (1), (2a)/(2b), (3)
    with pytest.raises(ValueError, match="align"):
        numbered_equations(r"\begin{align} x \end{align}")


def test_comments_cite_equations_by_the_doc_numbers() -> None:
    n_eq = len(sections(DOC.read_text(encoding="utf-8")))
    files = [
        p
        for d in ("common", "services", "cli", "tests", "docs", "bench", "scripts")
        for p in (ROOT / d).rglob("*")
        if p.suffix in (".py", ".md")
    ] + [ROOT / "README.md"]
    bad: list[str] = []
    for path in files:
        if path in (DOC, Path(__file__).resolve()):
            continue
        for i, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
            where = f"{path.relative_to(ROOT)}:{i}"
            bad += [f"{where}: by name: {m.group(0)!r}" for m in LABEL_CITE.finditer(line)]
            for m in NUMBER_CITE.finditer(line):
                bad += [f"{where}: eq. {k} > {n_eq}" for k in m.groups() if k is not None and int(k) > n_eq]
            bad += [
                f"{where}: Dynamics Reward is eq. {DYN_REWARD_EQ}, not {m.group(1)}"
                for m in DYN_REWARD_CITE.finditer(line)
                if int(m.group(1)) != DYN_REWARD_EQ
            ]
    assert bad == [], "\n".join(bad)

"""The tree stays `ruff check` and `ruff format` clean (the configuration in pyproject.toml), and
evojax's own modules are imported at module top except where a comment says why not."""

import ast
import io
import os
import pathlib
import re
import subprocess
import sys
import tokenize

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _ruff(*args):
    return subprocess.run(
        [sys.executable, "-m", "ruff", *args], cwd=ROOT, capture_output=True, text=True
    )


def test_ruff_check_is_clean():
    r = _ruff("check", "--no-cache", ".")
    assert r.returncode == 0, r.stdout[-4000:] + r.stderr[-2000:]


def test_ruff_format_is_clean():
    r = _ruff("format", "--check", "--no-cache", ".")
    assert r.returncode == 0, r.stdout[-4000:] + r.stderr[-2000:]


# where an in-function import of an evojax module needs its reason beside it
LAZY_IMPORT_FILES = ("evojax", "eval.py", "train.py")
_DIRECTIVE = re.compile(r"#\s*(noqa\b|type:|pragma\b|fmt:)")


def _reason_lines(source: str) -> set[int]:
    """Lines holding a comment that is more than a tool directive (noqa, type:, pragma, fmt:)."""
    tokens = tokenize.generate_tokens(io.StringIO(source).readline)
    return {
        t.start[0] for t in tokens if t.type == tokenize.COMMENT and not _DIRECTIVE.match(t.string)
    }


def _unexplained_lazy_imports(path: pathlib.Path) -> list[str]:
    """'file:line: statement' of each import of an evojax module (absolute or relative) inside a
    function body with no comment on its first line or on a comment line right above it."""
    source = path.read_text()
    lines, reasons = source.splitlines(), _reason_lines(source)
    found = []

    def ours(node) -> bool:
        if isinstance(node, ast.ImportFrom):
            names = [node.module or ""]
            if node.level:
                return True
        else:
            names = [a.name for a in node.names]
        return any(n == "evojax" or n.startswith("evojax.") for n in names)

    def visit(node, in_function: bool) -> None:
        for child in ast.iter_child_nodes(node):
            if in_function and isinstance(child, (ast.Import, ast.ImportFrom)) and ours(child):
                n = child.lineno
                above = n > 1 and n - 1 in reasons and lines[n - 2].lstrip().startswith("#")
                if n not in reasons and not above:
                    found.append(f"{os.path.relpath(path, ROOT)}:{n}: {lines[n - 1].strip()}")
            visit(child, in_function or isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef)))

    visit(ast.parse(source), False)
    return found


def test_evojax_imports_are_at_module_top_or_say_why_not():
    root = pathlib.Path(ROOT)
    files = []
    for name in LAZY_IMPORT_FILES:
        p = root / name
        files += sorted(p.rglob("*.py")) if p.is_dir() else [p]
    assert len(files) > 50, files  # the walk found the package
    found = [line for f in files for line in _unexplained_lazy_imports(f)]
    assert not found, (
        "in-function imports of evojax modules: move them to the module top, or (an import cycle, "
        "a heavy or optional dependency, an import-order constraint) keep them with a comment "
        "saying why on the same line or the line above:\n" + "\n".join(found)
    )


def test_the_lazy_import_check_sees_what_it_should(tmp_path):
    f = tmp_path / "probe.py"
    cases = (
        "from evojax import envs\n",
        "import evojax.checkpoint as ck\n",
        "from . import sibling\n",
        "from evojax import envs  # noqa: F401\n",
    )
    fine = (
        "import jax\n",
        "from evojax import envs  # lazy: imports mujoco\n",
        "# lazy: an import cycle with evojax.x\nfrom evojax import envs\n",
    )
    for body, want in [(c, 1) for c in cases] + [(c, 0) for c in fine]:
        f.write_text("def f():\n" + "".join(f"    {line}\n" for line in body.splitlines()))
        assert len(_unexplained_lazy_imports(f)) == want, body
    f.write_text("def f():\n    def g():\n        x = 1\n        from evojax import cli\n")
    assert len(_unexplained_lazy_imports(f)) == 1  # nested functions too
    f.write_text("from evojax import envs\n\n\nclass A:\n    import evojax.cli\n")
    assert _unexplained_lazy_imports(f) == []  # module and class bodies are not functions


def test_importing_the_trainer_and_the_envs_starts_no_jax_backend():
    """jax.distributed.initialize must come before any backend starts: a process may import the
    trainer, eval.py and the envs (whose module constants stay numpy) and then form its group."""
    code = (
        "import evojax.envs, evojax.training.trainer, eval\n"
        "from jax._src import xla_bridge\n"
        "print(sorted(xla_bridge._backends))\n"
    )
    r = subprocess.run(
        [sys.executable, "-c", code],
        cwd=ROOT,
        capture_output=True,
        text=True,
        env=dict(os.environ, JAX_PLATFORMS="cpu"),
        timeout=300,
    )
    assert r.returncode == 0, r.stderr[-3000:]
    assert r.stdout.strip().splitlines()[-1] == "[]", r.stdout
